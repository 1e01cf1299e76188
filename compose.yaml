# reflexnav on containers: the router and robot-side services on the robot,
# the scorers on a GPU box. First version: one host, one image per side.
#   docker compose up            # everything on one machine
# Set ROUTER to the robot's address to run the scorers elsewhere.
x-robot: &robot
  build: { context: ., target: robot }
  network_mode: host
  restart: unless-stopped
  environment:
    REFLEXNAV_CONNECT: ${ROUTER:-tcp/127.0.0.1:7447}
x-gpu: &gpu
  build: { context: ., target: gpu }
  network_mode: host
  restart: unless-stopped
  environment:
    REFLEXNAV_CONNECT: ${ROUTER:-tcp/127.0.0.1:7447}
    HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-0}

services:
  router:
    <<: *robot
    command: reflexnav router --listen tcp/0.0.0.0:7447
  camera:
    <<: *robot
    command: python -m services.camera
    depends_on: [router]
  fusion:
    <<: *robot
    command: python -m services.fusion
    depends_on: [router]
  base:
    <<: *robot
    command: python -m services.base
    depends_on: [router]
  clip:
    <<: *gpu
    command: python -m services.clip
    depends_on: [router]
  detic:
    <<: *gpu
    command: python -m services.detic
    depends_on: [router]
