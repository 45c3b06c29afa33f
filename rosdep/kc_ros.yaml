# rosdep keys of kc_ros that rosdistro's rosdep database lacks (README, Install with rosdep):
# the Python libraries that only PyPI has, installed with pip. Add this file to the sources:
#   echo "yaml file://$PWD/rosdep/kc_ros.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-kc_ros.list
#   rosdep update
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  fedora:
    pip:
      packages: [mcap]
  osx:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
python3-ezc3d-pip:
  debian:
    pip:
      packages: [ezc3d]
  fedora:
    pip:
      packages: [ezc3d]
  osx:
    pip:
      packages: [ezc3d]
  ubuntu:
    pip:
      packages: [ezc3d]
python3-threadpoolctl-pip:
  debian:
    pip:
      packages: [threadpoolctl]
  fedora:
    pip:
      packages: [threadpoolctl]
  osx:
    pip:
      packages: [threadpoolctl]
  ubuntu:
    pip:
      packages: [threadpoolctl]
