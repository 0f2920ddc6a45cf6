# Granular control on a real ROS 2 Jazzy install (no PyPI ROS wheels).
#
#   docker build -f docker/Dockerfile -t granular-control .
#   docker run --rm -it granular-control make demo
#
# The ROS packages (rclpy, messages, rosidl generators, ros2cli) come from the ros:jazzy
# image and rosdep; the Python dependencies that ROS does not provide (torch, taichi,
# rosbags, ...) come from requirements/lock.txt without its ros-* wheels. No Docker engine
# exists on the project's CI machines, so this file is kept correct by reading (README) and
# by tests/test_setup_paths.py, which runs setup.sh's system-ROS detection and requirement
# filter on a fake /opt/ros/jazzy.
#
# Python: ros:jazzy is Ubuntu 24.04 with Python 3.12, while requirements/lock.txt was made on
# 3.11 (the PyPI ROS wheels are cp311 only). The system-ROS path uses the image's Python and
# installs only the non-ROS pins (scripts/noros_requirements.py, numpy from the distribution);
# each of those pins has a cp312 manylinux wheel (checked with `pip install --dry-run
# --python-version 3.12 --only-binary :all:` for scipy, torch, taichi, ray; the rest are pure
# Python).
FROM ros:jazzy

# DDS stays on loopback through env.sh (config/fastdds_loopback.xml); GRAN_DDS_MULTIHOST=1
# at `docker run -e` time turns that off for a multi-host set-up.
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN apt-get update && apt-get install -y --no-install-recommends \
        python3-venv python3-pip python3-dev strace \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/granular-control

# Package manifests first, so that the rosdep layer is cached across source edits.
COPY src/gran_msgs/package.xml src/gran_msgs/package.xml
COPY src/gran_common/package.xml src/gran_common/package.xml
COPY src/gran_sim/package.xml src/gran_sim/package.xml
COPY src/gran_model/package.xml src/gran_model/package.xml
COPY src/gran_ddp/package.xml src/gran_ddp/package.xml
COPY src/gran_eval/package.xml src/gran_eval/package.xml
# torch has no rosdep key that installs a CPU build; it comes from pip below.
RUN apt-get update && rosdep update --rosdistro jazzy \
    && rosdep install --from-paths src --ignore-src -y --rosdistro jazzy \
         --skip-keys "python3-torch" \
    && rm -rf /var/lib/apt/lists/*

COPY requirements requirements
COPY scripts scripts
COPY tools tools
COPY Makefile pyproject.toml conftest.py ./
COPY src src
COPY tests tests
COPY bench bench
COPY docs docs
COPY config config
# the reference model: the default command (make demo) plans with models/reference
COPY models models

# scripts/setup.sh sees /opt/ros/jazzy: it makes .venv with --system-site-packages, installs
# the non-ROS pins, uses the real `ros2`, and builds the workspace with colcon into ros_ws/.
SHELL ["/bin/bash", "-c"]
RUN source /opt/ros/jazzy/setup.bash && GRAN_PYTHON=python3 bash scripts/setup.sh

CMD ["bash", "-c", "source env.sh && make demo"]
