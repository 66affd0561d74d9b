# Mutual TLS between the containers (`--tls`): the router listens on tls/[::]:7447, every
# service connects to tls/router:7447 and presents its role's certificate; both sides check the
# other's against the CA (the router's names DNS:router). On top of the credentials and the
# ACL, which stay as they are.
#
#   docker/make-tls.sh SCENARIO ./secrets/SCENARIO/tls     # CA, router and roles (openssl)
#   docker compose -f docker-compose.yml -f docker/compose.tls.yml up --build --exit-code-from gcu
#
# `DCUAV_TLS=1 make compose [SCENARIO=...]` does both (docs/compose.md).
services:
  router:
    environment:
      DCUAV_ZENOH_LISTEN: "tls/[::]:7447"
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/router.pem:/run/secrets/dcuav-tls/router.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/router.key:/run/secrets/dcuav-tls/router.key:ro"]
  gcu:
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/gcu.pem:/run/secrets/dcuav-tls/gcu.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/gcu.key:/run/secrets/dcuav-tls/gcu.key:ro"]
  logger:
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/recorder.pem:/run/secrets/dcuav-tls/recorder.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/recorder.key:/run/secrets/dcuav-tls/recorder.key:ro"]
  uav1:
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV1_ID:-uav1}.pem:/run/secrets/dcuav-tls/${DCUAV_UAV1_ID:-uav1}.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV1_ID:-uav1}.key:/run/secrets/dcuav-tls/${DCUAV_UAV1_ID:-uav1}.key:ro"]
  uav2:
    profiles: ["multi"]
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV2_ID:-uav2}.pem:/run/secrets/dcuav-tls/${DCUAV_UAV2_ID:-uav2}.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV2_ID:-uav2}.key:/run/secrets/dcuav-tls/${DCUAV_UAV2_ID:-uav2}.key:ro"]
  uav3:
    profiles: ["multi"]
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV3_ID:-uav3}.pem:/run/secrets/dcuav-tls/${DCUAV_UAV3_ID:-uav3}.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV3_ID:-uav3}.key:/run/secrets/dcuav-tls/${DCUAV_UAV3_ID:-uav3}.key:ro"]
  uav4:
    profiles: ["multi"]
    environment:
      DCUAV_ZENOH_CONNECT: tls/router:7447
      DCUAV_TLS_DIR: /run/secrets/dcuav-tls
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/ca.pem:/run/secrets/dcuav-tls/ca.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV4_ID:-uav4}.pem:/run/secrets/dcuav-tls/${DCUAV_UAV4_ID:-uav4}.pem:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/tls/${DCUAV_UAV4_ID:-uav4}.key:/run/secrets/dcuav-tls/${DCUAV_UAV4_ID:-uav4}.key:ro"]
