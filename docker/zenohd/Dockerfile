# The official Zenoh router image, as the router service of docker/compose.zenohd.yml: nothing
# is added (compose builds this instead of pulling, so that the override can replace the
# router service's build of the project image).
ARG ZENOH_VERSION=1.10.2
# The stage is named like the project image's target that docker-compose.yml asks for (compose
# merges the override's build settings into the router's, target included).
FROM eclipse/zenoh:${ZENOH_VERSION} AS flight
