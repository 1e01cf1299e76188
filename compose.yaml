# reflexnav on containers, one profile per host (docs/deploy.md walks through it):
#
#   docker compose --profile robot up -d            # on the robot: router, camera, fusion, base, ROS 1 bridge
#   ROBOT=<robot-ip> docker compose --profile gpu up -d --scale clip=2   # on a GPU box: the scorers
#   docker compose --profile sim up                 # everything on one host, with the simulator
#
# The robot and GPU profiles are secured: mutual TLS between every process and the robot's router,
# whose access-control list decides who may publish what (deploy/zenoh/*.json5, certificates from
# scripts/gen-certs.sh in deploy/certs/). The sim profile talks over the host's loopback only.
#
# Every service setting is also an environment variable REFLEXNAV_<SERVICE>_<NAME>
# (e.g. REFLEXNAV_CAMERA_SOURCE=uvc:0); `python -m services.<name> --help` lists them. A service that
# cannot start for a reason a restart cannot fix (exit status 2: a wrong setting, weights missing
# offline) is tried three times and then left stopped (`docker compose logs <name>` shows the one
# line that says why); a crash (any other status) is retried the same way.

x-service: &service
  network_mode: host
  restart: on-failure:3
  init: true
  healthcheck: &health
    interval: 10s
    timeout: 5s
    start_period: 120s
    retries: 3

# The zenoh configs name their certificates relative to the working directory (/app in the images):
# deploy/certs holds only what the host needs (docs/deploy.md: never ca.key, never the operator's key
# on the robot). Each robot service has its own identity (deploy/zenoh/robot-<service>.json5), which
# the router's access-control list knows by its certificate's common name.
x-robot: &robot
  <<: *service
  build: { context: ., target: robot }
  image: reflexnav:robot-0.2.0
  volumes: &robot-volumes
    - ./deploy/zenoh:/app/deploy/zenoh:ro
    - ./deploy/certs:/app/deploy/certs:ro

x-gpu: &gpu
  <<: *service
  build: { context: ., target: gpu }
  image: reflexnav:gpu-0.2.0
  volumes: &gpu-volumes
    - ./deploy/zenoh:/app/deploy/zenoh:ro
    - ./deploy/certs:/app/deploy/certs:ro
    - models:/cache/huggingface
  environment: &gpu-env
    # ROBOT must be a name or address the router's certificate carries (scripts/gen-certs.sh arguments).
    REFLEXNAV_CONNECT: tls/${ROBOT:-robot.local}:7447
    HF_HOME: /cache/huggingface
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

x-sim: &sim
  <<: *service
  build: { context: ., target: gpu }
  image: reflexnav:gpu-0.2.0
  environment: &sim-env
    REFLEXNAV_CONNECT: tcp/127.0.0.1:7447

services:
  # -- the robot -------------------------------------------------------------------------------
  router:
    <<: *robot
    profiles: [robot]
    command: reflexnav router --zenoh-config deploy/zenoh/robot-router.json5 --listen tls/0.0.0.0:7447
    healthcheck:
      <<: *health
      # The health identity may read liveliness tokens and nothing else (scripts/gen-certs.sh --identity health).
      test: [CMD, reflexnav, status, --duration-s, "0.1", --require, launcher,
             --zenoh-config, deploy/zenoh/health-client.json5, --connect, tls/127.0.0.1:7447]
  camera:
    <<: *robot
    profiles: [robot]
    command: python -m services.camera
    environment:
      REFLEXNAV_ZENOH_CONFIG: deploy/zenoh/robot-camera.json5
      REFLEXNAV_CAMERA_SOURCE: ${CAMERA_SOURCE:-uvc:0}
      REFLEXNAV_CAMERA_ENCODING: jpeg  # the scorers are on another host
    devices: ["${CAMERA_DEVICE:-/dev/video0}:/dev/video0"]
    group_add: [video]
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, camera] }
    depends_on: [router]
  fusion:
    <<: *robot
    profiles: [robot]
    command: python -m services.fusion
    environment: { REFLEXNAV_ZENOH_CONFIG: deploy/zenoh/robot-fusion.json5 }
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, fusion] }
    depends_on: [router]
  base:
    <<: *robot
    profiles: [robot]
    command: python -m services.base --base ros1
    # The e-stop latch outlives the container: an engaged e-stop holds after any restart of the robot.
    volumes:
      - ./deploy/zenoh:/app/deploy/zenoh:ro
      - ./deploy/certs:/app/deploy/certs:ro
      - robot-state:/var/lib/reflexnav
    environment:
      REFLEXNAV_ZENOH_CONFIG: deploy/zenoh/robot-base.json5
      REFLEXNAV_BASE_ESTOP_STATE: /var/lib/reflexnav/estop.json
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, base] }
    depends_on: [router]
  ros-bridge:
    # zenoh-bridge-ros1 restricted to the three topics: every bridging mode off, then those on. It must be
    # a build on zenoh 1.x (0.x bridges, such as release 1.0.0-rc.1, cannot join this router): the
    # nightly `master` by default; pin the digest you validated on your robot with ROS_BRIDGE_IMAGE.
    # Its config names deploy/certs/... relative to its working directory.
    <<: *service
    profiles: [robot]
    image: ${ROS_BRIDGE_IMAGE:-eclipse/zenoh-bridge-ros1:master}
    working_dir: /
    volumes:
      - ./deploy/zenoh:/deploy/zenoh:ro
      - ./deploy/certs:/deploy/certs:ro
    command: >-
      --config deploy/zenoh/robot-ros-bridge.json5
      --ros_master_uri ${ROS_MASTER_URI:-http://localhost:11311}
      --subscriber_bridging_mode disabled --publisher_bridging_mode disabled
      --service_bridging_mode disabled --client_bridging_mode disabled
      --subscriber_topic_custom_bridging_mode '{"/cmd_vel": "auto"}'
      --publisher_topic_custom_bridging_mode '{"/base_scan": "auto", "/odom": "auto"}'
    healthcheck: { disable: true }
    depends_on: [router]

  # -- the GPU box -----------------------------------------------------------------------------
  clip:
    <<: *gpu
    profiles: [gpu]
    command: python -m services.clip --namespace '*'
    environment:
      <<: *gpu-env
      REFLEXNAV_ZENOH_CONFIG: deploy/zenoh/gpu-clip.json5
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, clip] }
  detic:
    <<: *gpu
    profiles: [gpu]
    command: python -m services.detic --namespace '*'
    environment:
      <<: *gpu-env
      REFLEXNAV_ZENOH_CONFIG: deploy/zenoh/gpu-detic.json5
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, detic] }

  # -- one host with the simulator (what `reflexnav demo` runs) ---------------------------------
  sim-router:
    <<: *sim
    profiles: [sim]
    command: reflexnav router --listen tcp/127.0.0.1:7447
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, launcher] }
  sim:
    <<: *sim
    profiles: [sim]
    command: python -m services.sim --scene ${SCENE:-basic}
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, sim] }
    depends_on: [sim-router]
  sim-base:
    <<: *sim
    profiles: [sim]
    command: python -m services.base --base ros1
    volumes: ["sim-state:/var/lib/reflexnav"]
    environment:
      <<: *sim-env
      REFLEXNAV_BASE_ESTOP_STATE: /var/lib/reflexnav/estop.json
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, base] }
    depends_on: [sim-router]
  sim-fusion:
    <<: *sim
    profiles: [sim]
    command: python -m services.fusion
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, fusion] }
    depends_on: [sim-router]
  sim-clip:
    <<: *sim
    profiles: [sim]
    command: python -m services.clip --clip-backend oracle
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, clip] }
    depends_on: [sim-router]
  sim-detic:
    <<: *sim
    profiles: [sim]
    command: python -m services.detic --detector oracle
    healthcheck: { <<: *health, test: [CMD, reflexnav, status, --duration-s, "0.1", --require, detic] }
    depends_on: [sim-router]

volumes:
  # The base's e-stop latch (--estop-state), kept across restarts of its container.
  robot-state:
  sim-state:
  # The models download once into this volume (ViT-B-32 openai, OWL-ViT base-patch32), then
  # HF_HUB_OFFLINE=1 keeps the scorers off the network.
  models:
