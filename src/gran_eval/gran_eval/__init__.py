"""Recording, replay and evaluation (RMSE, Chamfer, EMD, report) of granular-control runs, and the closed-loop demo."""
