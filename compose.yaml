# reflexnav on containers: the router and robot-side services on the robot,
# the scorers on a GPU box.
#
#   docker compose up                                  # everything on one machine
#   docker compose up router camera fusion base        # on the robot
#   ROUTER=tcp/<robot-ip>:7447 docker compose up clip detic   # on the GPU box
#   docker compose up --scale clip=2 ...               # more scorers: each takes the newest frame
#
# Every service setting is also an environment variable REFLEXNAV_<SERVICE>_<NAME>
# (e.g. REFLEXNAV_CAMERA_SOURCE=uvc:0, REFLEXNAV_BASE_BASE=ros1); see
# `python -m services.<name> --help`. Model weights are cached in the
# `hf-cache` volume: the first start downloads them (ViT-B-32 openai,
# OWL-ViT base-patch32); set HF_HUB_OFFLINE=1 once they are there, or mount
# local checkpoints and point --clip-pretrained / --owlvit-model at them.
x-robot: &robot
  build: { context: ., target: robot }
  image: reflexnav:robot
  network_mode: host
  restart: unless-stopped
  environment: &robot-env
    REFLEXNAV_CONNECT: ${ROUTER:-tcp/127.0.0.1:7447}
x-gpu: &gpu
  build: { context: ., target: gpu }
  image: reflexnav:gpu
  network_mode: host
  restart: unless-stopped
  environment: &gpu-env
    REFLEXNAV_CONNECT: ${ROUTER:-tcp/127.0.0.1:7447}
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}
    HF_HOME: /cache/huggingface
  volumes:
    - hf-cache:/cache/huggingface
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  router:
    <<: *robot
    command: reflexnav router --listen tcp/0.0.0.0:7447
  camera:
    <<: *robot
    command: python -m services.camera
    environment:
      <<: *robot-env
      REFLEXNAV_CAMERA_SOURCE: ${CAMERA_SOURCE:-synthetic}
      # jpeg when the scorers are on another host, rgb8 on one host
      REFLEXNAV_CAMERA_ENCODING: ${CAMERA_ENCODING:-rgb8}
    # For the Insta360 Air: CAMERA_SOURCE=uvc:0 and uncomment
    # devices: ["/dev/video0:/dev/video0"]
    depends_on: [router]
  fusion:
    <<: *robot
    command: python -m services.fusion
    depends_on: [router]
  base:
    <<: *robot
    command: python -m services.base
    environment:
      <<: *robot-env
      REFLEXNAV_BASE_BASE: ${BASE:-none}
    depends_on: [router]
  clip:
    <<: *gpu
    command: python -m services.clip
    depends_on: [router]
  detic:
    <<: *gpu
    command: python -m services.detic
    depends_on: [router]

volumes:
  hf-cache:
