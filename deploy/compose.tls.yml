# TLS between every node and the router (docs/deployment.md, "TLS"): certificates in ./certs
# (ca.pem, router.pem, router.key; the router's names "router" and the host's name in its SAN).
#   docker compose -f docker-compose.yml -f deploy/compose.tls.yml up --build --exit-code-from master
x-tls: &tls
  COSIM_TLS_CA: /certs/ca.pem
  COSIM_CONNECT: tls/router:7447

services:
  router:
    environment:
      COSIM_LISTEN: tls/0.0.0.0:7447
      COSIM_TLS_CA: /certs/ca.pem
      COSIM_TLS_CERT: /certs/router.pem
      COSIM_TLS_KEY: /certs/router.key
    volumes:
      - ${COSIM_CERTS:-./certs}:/certs:ro
  robot:
    environment: *tls
    volumes:
      - ${COSIM_CERTS:-./certs}:/certs:ro
  workpiece:
    environment: *tls
    volumes:
      - ${COSIM_CERTS:-./certs}:/certs:ro
  master:
    environment: *tls
    volumes:
      - ${COSIM_CERTS:-./certs}:/certs:ro
