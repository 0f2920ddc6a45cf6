"""DDP / iLQR on the learned subspace dynamics.

Solver (:mod:`gran_ddp.ilqr`, reference :mod:`gran_ddp.ilqr_reference`), stacked state
(:mod:`gran_model.stacked_state`), granular system with the structured Jacobian
(:mod:`gran_ddp.granular_system`), costs (:mod:`gran_ddp.costs`), plan execution
(:mod:`gran_ddp.execution`), targets, offline planner and planner node.
"""
