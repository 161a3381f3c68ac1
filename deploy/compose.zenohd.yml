# The official eclipse/zenoh router instead of `cosim router` (docs/deployment.md):
#   docker compose -f docker-compose.yml -f deploy/compose.zenohd.yml up --build --exit-code-from master
# Keep its version the eclipse-zenoh version of the image (python -c "import importlib.metadata as m;
# print(m.version('eclipse-zenoh'))" inside it). Its image has no Python: the healthcheck asks the
# REST plugin the image starts on port 8000.
services:
  router:
    image: eclipse/zenoh:${COSIM_ZENOHD_VERSION:-1.10.2}
    build: !reset null
    init: true
    command: ["-c", "/etc/cosim/zenohd.json5"]
    volumes:
      - ./deploy/zenohd.json5:/etc/cosim/zenohd.json5:ro
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
