# syntax=docker/dockerfile:1
#
# Two images from one file:
#   robot  camera, fusion, base, the router, reflexnav status/say/estop: no torch (about 0.4 GB)
#   gpu    the scorers (clip, detic) on the CUDA build of torch 2.14.1 from PyPI, which carries its
#          own CUDA runtime: the host needs only the NVIDIA driver and container toolkit
#
#   docker build --target robot -t reflexnav:robot .
#   docker build --target gpu   -t reflexnav:gpu   .
#
# Dependencies are installed before the code is copied, so a code change rebuilds only the last
# layers. Both run as the unprivileged user `reflexnav` (uid 10001).

ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin reflexnav \
 && mkdir -p /cache/huggingface /etc/reflexnav /var/lib/reflexnav \
 && chown reflexnav:reflexnav /cache/huggingface /var/lib/reflexnav
WORKDIR /app
COPY pyproject.toml constraints.txt ./
COPY scripts/requirements.py scripts/

FROM base AS robot
RUN python scripts/requirements.py ros > /tmp/requirements.txt \
 && pip install -c constraints.txt -r /tmp/requirements.txt
COPY README.md ./
COPY common ./common
COPY services ./services
RUN pip install --no-deps . && rm -rf build *.egg-info
USER reflexnav

FROM base AS gpu
RUN pip install -c constraints.txt torch torchvision
RUN python scripts/requirements.py ros models > /tmp/requirements.txt \
 && pip install -c constraints.txt -r /tmp/requirements.txt
ENV HF_HOME=/cache/huggingface
COPY README.md ./
COPY common ./common
COPY services ./services
RUN pip install --no-deps . && rm -rf build *.egg-info
USER reflexnav
