# TLS between every node and the router (docs/deployment.md, "TLS"): certificates in ./certs
# (ca.pem, router.pem, router.key; the router's names "router" and the host's name in its SAN).
#   docker compose -f docker-compose.yml -f deploy/compose.tls.yml up --build --exit-code-from master
# TLS on every link and the door (COSIM_ZENOH_AUTH=1, the compose file's default) on every one:
# each link is with a holder of the key and keeps its bytes, so no message needs a seal of its own
# (COSIM_SEAL=0; docs/protocol.md "Trust"; set COSIM_SEAL=1 to keep it anyway)
x-tls: &tls
  COSIM_TLS_CA: /certs/ca.pem
  COSIM_CONNECT: tls/router:7447
  COSIM_SEAL: ${COSIM_SEAL:-0}

services:
  router:
    environment:
      COSIM_LISTEN: tls/0.0.0.0:7447
      COSIM_TLS_CA: /certs/ca.pem
      COSIM_TLS_CERT: /certs/router.pem
      COSIM_TLS_KEY: /certs/router.key
      COSIM_SEAL: ${COSIM_SEAL:-0}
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
