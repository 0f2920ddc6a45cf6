# Sourced by make test / demo / reproduce: export a ROS_DOMAIN_ID that no other run on this host
# holds, as a lease on /tmp/gran_ros_domains/<id>.lock (the lock files of
# gran_common.ros_domain), held by the sourcing shell and its children until they exit.
# $1: an id to use instead (no lease taken), e.g. from GRAN_TEST_DOMAIN_ID.
lease_ros_domain() {
  if [[ -n "${1:-}" ]]; then
    export ROS_DOMAIN_ID="$1"
    return 0
  fi
  mkdir -p /tmp/gran_ros_domains
  local id
  for id in $(shuf -i 1-101); do
    exec {GRAN_LEASE_FD}<>"/tmp/gran_ros_domains/$id.lock"
    if flock -n "$GRAN_LEASE_FD"; then
      export ROS_DOMAIN_ID="$id"
      return 0
    fi
    exec {GRAN_LEASE_FD}>&-
  done
  echo "every ROS domain id 1..101 is leased on this host (locks in /tmp/gran_ros_domains)" >&2
  return 1
}
