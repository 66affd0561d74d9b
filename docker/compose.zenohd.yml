# The router as the official image (zenohd, eclipse/zenoh at the Python library's version)
# instead of `dcuav router`: for machines that can pull from Docker Hub (not these: it is not
# run by the tests). The same listen endpoint, no multicast scouting, the same dictionary and
# access control (zenohd reads acl.json5 as its configuration file), no REST API.
#
#   docker compose build               # the project image, built by the router service
#   docker compose -f docker-compose.yml -f docker/compose.zenohd.yml up --exit-code-from gcu
#
# zenohd installs no SIGTERM handler (as PID 1 it would ignore `docker compose stop` for the
# whole grace period): it runs under an init.
services:
  router:
    build:
      context: docker/zenohd
      args:
        ZENOH_VERSION: "1.10.2"
    image: eclipse/zenoh:1.10.2
    init: true
    command: ["-c", "/run/secrets/dcuav/acl.json5", "--cfg", "transport/auth/usrpwd/dictionary_file:\"/run/secrets/dcuav/users.txt\"", "--listen", "tcp/[::]:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
