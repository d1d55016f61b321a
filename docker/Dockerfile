# TopoFold in a container: the same setup as the README's two commands (./run creates .venv and
# installs pyproject.toml), so what CI tests is what this image contains.
#   docker build -f docker/Dockerfile -t topofold .
#   docker run --rm -v "$PWD/runs:/home/topofold/topofold/runs" topofold            # main job
#   docker run --rm topofold ./run test -q                                           # tests
#   docker run --rm -p 8765:8765 topofold bash -c \
#     './run launch sim_fold & ./run launch foxglove -p foxglove_bridge.host:=0.0.0.0'  # Foxglove
FROM python:3.11-slim-bookworm

# git: used by setuptools for the editable install; libgl/libglib: OpenCV and PyBullet rendering.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        git=1:2.39.* \
        libgl1=1.6.* \
        libglib2.0-0=2.74.* \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --shell /bin/bash --uid 1000 topofold
USER 1000:1000
WORKDIR /home/topofold/topofold

COPY --chown=1000:1000 . .

# First use of ./run creates .venv and installs everything, exactly as on a fresh machine.
ENV ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
    PYTHONUNBUFFERED=1
RUN ./run --version

# the Foxglove bridge's WebSocket (./run launch foxglove; bind 0.0.0.0 in a container)
EXPOSE 8765

CMD ["./run", "fold"]
