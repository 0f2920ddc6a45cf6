"""Benchmark of the learned model on the CPU.

Measures (median of --repeat runs):
* a 90-frame open-loop GNN rollout, batch 1 (LearnedModel.rollout_reduced and the stacked
  StackedTransition.rollout), and per episode when --rollout-batch episodes are rolled out
  together;
* the Jacobians (A [90, n, n], Bu [90, n, 1]) over a 90-step horizon, one batched call,
  float32 and float64;
* one step (batch 1 and 4) and the rollouts of the fused torch path (gran_model.gnn_fast)
  and of the NumPy path (gran_model.gnn_numpy) beside the reference, same inputs;
* training throughput (samples/s: forward + backward + Adam step, batch --batch with noise).
With --sim it also imports gran_sim lazily and times one default simulator episode in the
same run (reset + F-1 steps; and per episode with 16 episodes per kernel launch) for the
speed-up factors, single against single and batched against batched.

Usage:
  PYTHONPATH=src/gran_common:src/gran_sim:src/gran_model .venv/bin/python bench/bench_model.py
      [--model MODEL_DIR] [--threads 1] [--repeat 3] [--sim] [--json OUT.json]
Without --model an untrained model of the default size (m = 8, C = 5, n_b = 8, latent 64,
M = 3, MLPs 2 x 64) is built on synthetic data (timings do not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch


def _median_time(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm-up (first call allocates, vmap traces)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def gemm_rate(threads: int, repeat: int = 20) -> dict[str, float]:
    """Measured float32 GEMM rates [GFLOP/s] of this process (its thread policy): a large
    square product (the machine's practical peak) and a product of the GNN's own shape
    (a 64 x 64 layer on the 240 edges of 16 batch-1 graphs, small-matrix efficiency)."""
    out = {}
    for name, (m, k, n) in {"gemm_gflops_peak": (1024, 1024, 1024),
                            "gemm_gflops_layer": (64, 64, 240 * 16)}.items():
        a = torch.rand(m, k)
        b = torch.rand(k, n)
        a @ b
        t = _median_time(lambda a=a, b=b: [a @ b for _ in range(repeat)], 3) / repeat
        out[name] = 2.0 * m * k * n / t / 1e9
    return out


def arithmetic_floor(fast, Xs: torch.Tensor, U: torch.Tensor, x1: torch.Tensor,
                     u1: torch.Tensor, peak_gflops: float) -> dict[str, float]:
    """FLOPs of the fast path's step (batch 1) and of its Jacobians over the horizon, counted
    by torch.utils.flop_counter on the eager kernel (the scripted one runs the same
    products), and the time they take at ``peak_gflops``: no implementation of these
    products on this CPU can be faster (a lower bound, the targets stand beside it)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc, torch.no_grad():
        fast.kernel.step(x1, u1)
    step = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        fast.jacobians(Xs, U)
    jac = fc.get_total_flops()
    return {"step_mflop": step / 1e6, "jacobians_gflop": jac / 1e9,
            "step_ms_floor": 1e3 * step / (peak_gflops * 1e9),
            "jacobians_s_floor": jac / (peak_gflops * 1e9)}


def build_default_model(latent: int, mp_steps: int, box_particles: int):  # noqa: ANN201
    from gran_model.data import make_windows, reduce_episode
    from gran_model.features import compute_stats
    from gran_model.gnn import GNS
    from gran_model.pca import fit_pca
    from gran_model.synthetic import make_synthetic_episodes
    from gran_model.training import TrainConfig
    from gran_model.transition import LearnedModel

    eps = make_synthetic_episodes(num_episodes=4, num_particles=200, hidden_modes=5,
                                  frames=96, nonlinear=1.0, seed=0)
    pca = fit_pca([e.positions for e in eps], num_modes=8)
    red = [reduce_episode(e, pca, box_particles) for e in eps]
    w = make_windows(red, 5)
    stats = compute_stats(w, [r.box_particles for r in red], 1 / 60)
    cfg = TrainConfig(latent=latent, mlp_hidden=latent, mp_steps=mp_steps,
                      num_box_particles=box_particles).gns_config(8, 1 / 60)
    torch.manual_seed(0)
    model = LearnedModel(GNS(cfg, stats), pca, red[0].box_particles)
    return model.eval(), red, w


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="trained model directory (default: untrained)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch/BLAS threads (default $GRAN_THREADS, else 1)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--batch", type=int, default=64, help="training batch size")
    p.add_argument("--latent", type=int, default=64)
    p.add_argument("--mp-steps", type=int, default=3)
    p.add_argument("--box-particles", type=int, default=8)
    p.add_argument("--sim", action="store_true", help="also time one gran_sim episode")
    p.add_argument("--json", default=None, help="write the results as JSON")
    p.add_argument("--rollout-batch", type=int, default=64,
                   help="episodes rolled out together for the throughput figure")
    p.add_argument("--big-batch", type=int, default=1024,
                   help="episodes rolled out together by the fast path (throughput)")
    a = p.parse_args(argv)
    from gran_common.threads import apply_thread_policy

    apply_thread_policy(a.threads)
    model, red, w = build_default_model(a.latent, a.mp_steps, a.box_particles)
    if a.model:
        from gran_model.model_io import load_model

        model = load_model(a.model)
        from gran_model.data import make_windows, reduce_episode
        from gran_model.synthetic import make_synthetic_episodes

        eps = make_synthetic_episodes(num_episodes=2, num_particles=model.pca.num_particles,
                                      hidden_modes=5, frames=96, seed=0)
        red = [reduce_episode(e, model.pca, model.config.num_box_particles) for e in eps]
        w = make_windows(red, model.history)
    C, H = model.history, a.horizon
    ep = red[0]
    from gran_common.threads import resolve_threads

    res: dict[str, object] = {"threads": resolve_threads(a.threads), "horizon": H, "config":
                              model.config.to_dict(), "state_dim": model.state_dim,
                              "parameters": sum(p.numel() for p in model.parameters())}
    box = np.concatenate([ep.box, np.repeat(ep.box[-1:], max(0, C + 1 + H - ep.num_frames), 0)])
    acc = np.zeros(C + H)
    acc[: ep.accel.shape[0]] = ep.accel[: C + H]
    res["rollout_reduced_s"] = _median_time(
        lambda: model.rollout_reduced(ep.z[: C + 1], box[: C + 1 + H], acc), a.repeat)
    X0 = model.transition.stacked_state(ep.z[: C + 1], ep.box[: C + 1])
    U = torch.as_tensor(acc[C: C + H, None], dtype=torch.float32)
    res["rollout_stacked_s"] = _median_time(lambda: model.transition.rollout(X0, U), a.repeat)
    # throughput: B episodes advanced together (one batched network call per frame)
    B = a.rollout_batch
    XB = X0.reshape(1, -1).expand(B, -1).contiguous()
    UB = U.reshape(1, H, 1).expand(B, -1, -1)

    @torch.no_grad()
    def batched() -> None:
        x = XB
        for k in range(H):
            x = model.transition.step(x, UB[:, k])

    res["rollout_batched_per_episode_s"] = _median_time(batched, a.repeat) / B
    Xs = model.transition.rollout(X0, U)[:-1]
    res["jacobians_float32_s"] = _median_time(lambda: model.jacobians(Xs, U), a.repeat)
    # ---- the fast path (gran_model.gnn_fast) beside the reference, same inputs
    fast = model.fast_path()
    eager = model.fast_path(script=False)
    x1, u1 = X0.reshape(1, -1), U[:1, 0]
    reps = 200

    def per_call(fn: Callable[[], object]) -> float:
        return _median_time(lambda: [fn() for _ in range(reps)], a.repeat) / reps

    with torch.no_grad():
        res["step_ms_reference"] = 1e3 * per_call(lambda: model.transition.step(x1, U[:1]))
        res["step_ms_fast_eager"] = 1e3 * per_call(lambda: eager.kernel.step(x1, u1))
        res["step_ms_fast"] = 1e3 * per_call(lambda: fast.scripted.step(x1, u1))
    # ---- the NumPy path (gran_model.gnn_numpy; float64 states, float32 layers)
    nump = model.numpy_path()
    x1n, u1n = x1.double().numpy(), u1.double().numpy()
    x4, u4 = x1.repeat(4, 1), u1.repeat(4)
    x4n, u4n = x4.double().numpy(), u4.double().numpy()
    with torch.no_grad():
        res["step_ms_numpy"] = 1e3 * per_call(lambda: nump.step(x1n, u1n))
        res["step_b4_ms_fast"] = 1e3 * per_call(lambda: fast.scripted.step(x4, u4))
        res["step_b4_ms_numpy"] = 1e3 * per_call(lambda: nump.step(x4n, u4n))
    X0n, Un = X0.double().numpy()[None], U[:, 0].double().numpy()[None]
    res["rollout_s_numpy"] = _median_time(lambda: nump.rollout(X0n, Un), a.repeat)
    XBn, UBn = XB.double().numpy(), UB[..., 0].double().numpy()
    res["rollout_batched_per_episode_s_numpy"] = _median_time(
        lambda: nump.rollout(XBn, UBn), a.repeat) / B
    res["jacobians_s_fast"] = _median_time(lambda: fast.jacobians(Xs, U), a.repeat)
    res.update(gemm_rate(a.threads))
    res.update(arithmetic_floor(eager, Xs, U, x1, u1, res["gemm_gflops_peak"]))
    res["jacobians_s_fast_vmap"] = _median_time(lambda: fast.jacobians(Xs, U, "vmap"),
                                                a.repeat)
    res["rollout_s_fast"] = _median_time(lambda: fast.rollout(X0[None], U[:, 0][None]),
                                         a.repeat)
    res["rollout_batched_per_episode_s_fast"] = _median_time(
        lambda: fast.rollout(XB, UB[..., 0].contiguous()), a.repeat) / B
    BB = a.big_batch
    XBB = X0.reshape(1, -1).expand(BB, -1).contiguous()
    UBB = U.reshape(1, H).expand(BB, -1).contiguous()
    res["rollout_big_batch"] = BB
    res["rollout_big_batch_per_episode_s_fast"] = _median_time(
        lambda: fast.rollout(XBB, UBB), 1) / BB
    m64 = model.double()
    res["jacobians_float64_s"] = _median_time(lambda: m64.jacobians(Xs.double(), U.double()),
                                              a.repeat)
    model = m64.float()
    # training throughput
    from gran_model.training import _loss

    gns = model.gns
    opt = torch.optim.Adam(gns.parameters(), lr=1e-4)
    S = len(w)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, S, size=a.batch)
    zt = torch.as_tensor(w.z_hist[idx], dtype=torch.float32)
    bt = torch.as_tensor(w.box_hist[idx], dtype=torch.float32)
    ut = torch.as_tensor(w.u[idx], dtype=torch.float32)
    nt = torch.as_tensor(w.z_next[idx], dtype=torch.float32)
    bp = model.box_particles.expand(a.batch, -1, -1)

    def train_step() -> None:
        loss = _loss(gns, zt, bt, ut, nt, bp, 0.1, None)
        opt.zero_grad()
        loss.backward()
        opt.step()

    steps = 10
    t = _median_time(lambda: [train_step() for _ in range(steps)], a.repeat)
    res["train_samples_per_s"] = steps * a.batch / t
    if a.sim:
        res.update(bench_sim(H, C))
        if "sim_episode_s" in res:
            res["rollout_speedup_vs_sim"] = res["sim_episode_s"] / res["rollout_reduced_s"]
            res["batched_speedup_vs_sim_batched"] = (res["sim_batched_per_episode_s"]
                                                     / res["rollout_batched_per_episode_s"])
            res["rollout_speedup_vs_sim_fast"] = res["sim_episode_s"] / res["rollout_s_fast"]
            res["batched_speedup_vs_sim_fast"] = (
                res["sim_batched_per_episode_s"] / res["rollout_batched_per_episode_s_fast"])
            res["big_batch_speedup_vs_sim_fast"] = (
                res["sim_batched_per_episode_s"]
                / res["rollout_big_batch_per_episode_s_fast"])
    import os

    res["load_average"] = os.getloadavg()[0]
    res["gpu"] = torch.cuda.is_available()
    for k, v in res.items():
        if k != "config":
            print(f"{k:28s} {v:.4g}" if isinstance(v, float) else f"{k:28s} {v}")
    print(f"\nreference vs fast path vs NumPy path (same run, load average "
          f"{res['load_average']:.2f}; GPU: "
          f"{'available' if res['gpu'] else 'none available, CPU only'})")
    print(f"  {'':38s} {'reference':>10s} {'fast':>10s} {'numpy':>10s} {'ref/best':>8s}")
    nan = float("nan")
    rows = [("one step, batch 1 [ms]", res["step_ms_reference"], res["step_ms_fast"],
             res["step_ms_numpy"], 0.2),
            ("one step, batch 4 [ms]", nan, res["step_b4_ms_fast"], res["step_b4_ms_numpy"],
             None),
            ("Jacobians over the horizon [s]", res["jacobians_float32_s"],
             res["jacobians_s_fast"], nan, 0.05),
            ("rollout, batch 1 [s]", res["rollout_stacked_s"], res["rollout_s_fast"],
             res["rollout_s_numpy"], None),
            (f"rollout per episode, batch {B} [s]", res["rollout_batched_per_episode_s"],
             res["rollout_batched_per_episode_s_fast"],
             res["rollout_batched_per_episode_s_numpy"], None),
            (f"rollout per episode, batch {BB} [s]", nan,
             res["rollout_big_batch_per_episode_s_fast"], nan, None)]
    for name, ref, new, new_np, target in rows:
        best = min(new, new_np) if new_np == new_np else new
        verdict = "" if target is None else f"target <= {target}: " + (
            "met" if best <= target else "NOT met")
        ratio = f"{ref / best:7.1f}x" if ref == ref else f"{'-':>8s}"
        print(f"  {name:38s} {ref:10.4g} {new:10.4g} {new_np:10.4g} {ratio}  {verdict}")
    print(f"  arithmetic floor at the measured GEMM peak {res['gemm_gflops_peak']:.0f} GFLOP/s "
          f"(GNN-layer shape {res['gemm_gflops_layer']:.0f}): step {res['step_mflop']:.2f} MFLOP "
          f"-> {res['step_ms_floor']:.3f} ms; Jacobians {res['jacobians_gflop']:.2f} GFLOP -> "
          f"{res['jacobians_s_floor']:.3f} s")
    if "sim_episode_s" in res:
        print(f"  simulator episode {res['sim_episode_s']:.3g} s, batched "
              f"{res['sim_batched_per_episode_s']:.3g} s per episode; fast rollout speed-up "
              f"{res['rollout_speedup_vs_sim_fast']:.0f}x (batch 1), "
              f"{res['batched_speedup_vs_sim_fast']:.0f}x (batch {B}), "
              f"{res['big_batch_speedup_vs_sim_fast']:.0f}x (batch {BB}); target >= 1000x")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


def bench_sim(horizon: int, history: int) -> dict[str, object]:
    """Time one default gran_sim episode (reset + C + horizon steps); lazy import."""
    try:
        import gran_sim
    except ImportError as exc:
        print(f"--sim: gran_sim not importable ({exc})", file=sys.stderr)
        return {"sim_error": str(exc)}
    SimConfig = getattr(gran_sim, "SimConfig", None)
    Simulator = getattr(gran_sim, "Simulator", None)
    if SimConfig is None or Simulator is None:
        return {"sim_error": "gran_sim does not export SimConfig and Simulator"}
    sim = Simulator(SimConfig(), arch="cpu")
    sim.reset(0)
    steps = history + horizon
    accel = np.zeros(steps)
    t = np.arange(horizon) / 60.0
    accel[history:] = 0.01 * (2 * np.pi * 2.0) ** 2 * np.sin(2 * np.pi * 2.0 * t)
    t0 = time.perf_counter()
    sim.reset(1)
    for a_x in accel:
        sim.step(float(a_x))
    single = time.perf_counter() - t0
    # the simulator's own throughput mode: 16 episodes per kernel launch
    from gran_sim.episodes import run_episodes
    run_episodes(SimConfig(), np.tile(accel, (16, 1)), list(range(16)), batch_size=16)
    t0 = time.perf_counter()
    run_episodes(SimConfig(), np.tile(accel, (16, 1)), list(range(16)), batch_size=16)
    return {"sim_episode_s": single, "sim_steps": steps,
            "sim_batched_per_episode_s": (time.perf_counter() - t0) / 16}


if __name__ == "__main__":
    sys.exit(main())
