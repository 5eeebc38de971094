# Sourced by every project script: keep ROS 2 discovery on this machine, on a private domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-73}"
export PYTHONUNBUFFERED=1
