# Two targets: `robot` (camera, fusion, base: no torch) and `gpu` (the scorers).
FROM python:3.11-slim AS robot
WORKDIR /app
COPY pyproject.toml README.md constraints.txt ./
COPY common ./common
COPY services ./services
RUN pip install --no-cache-dir '.[ros]'

FROM robot AS gpu
RUN pip install --no-cache-dir -c constraints.txt torch torchvision \
 && pip install --no-cache-dir -c constraints.txt '.[models]'
