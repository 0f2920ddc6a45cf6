"""Recording, replay and evaluation (RMSE, Chamfer, EMD, report) of granular-control runs,
and the closed-loop demo.

Modules: `metrics` (cloud distances), `recording` / `record` (bag recorder core / node),
`playback` / `play` (player core / node), `evaluation` / `evaluate_cli` (Table I metrics,
report, figures, comparison of runs), `rosio` (rclpy helpers of the nodes).
"""
