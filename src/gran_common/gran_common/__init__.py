"""Pure helpers shared by the granular-control packages (no rclpy at import time).

Modules: `topics` (names, types, frames), `timing` (step <-> stamp), `cloud` (PointCloud2
layout <-> numpy), `typestore` (rosbags typestore with gran_msgs), `bagio` (episode bags,
crash-safe streaming writer, recovery of killed bags), `conversions` (rclpy messages <->
numpy; the only module here that imports message classes, lazily).
"""
