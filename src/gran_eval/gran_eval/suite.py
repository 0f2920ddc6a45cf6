"""`ros2 run gran_eval suite`: closed-loop runs of many targets and modes on an engine.

Every (target, mode) case is one `closed_loop` run (simulator, model, planner and recorder as
`ros2 run` processes) in OUT/runs/<target>__<mode>/, executed as a task of a
gran_common.engine TaskEngine: a local process pool (--workers) or Ray (a private local
instance, or a cluster with --address; OUT must then be a directory every node sees). Each
run holds a gran_common.ros_domain lease, a ROS_DOMAIN_ID that no other run on its host
holds, and discovers on loopback only, so parallel runs never cross-talk. The results of all
cases go to OUT/suite_results.json (rewritten atomically after each case). After a run that
was evaluated, `ros2 run gran_eval settle --run` scores it settled (report/settled.json, in
the case's row as "settled"; --no-settle skips it).

Resumable: a case whose run directory has a summary.json that the suite completed (closed_loop
writes it, success or failure, and the suite adds the exit code once closed_loop returned) is
kept and not run again; any other run directory (its run was killed: no summary.json, or
closed_loop's provisional one) is removed and the case is run again. A Ray worker that dies
mid-case is retried.

  ros2 run gran_eval suite --model models/reference --targets example1 example2 \\
      --modes open_loop feedback mpc --out runs/suite --engine ray --workers 2
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gran_common.engine import EngineError, add_engine_arguments, engine_from_args
from gran_common.files import write_json_atomic

MODES = ("open_loop", "feedback", "mpc")
RESULTS_FILE = "suite_results.json"


@dataclass(frozen=True)
class SuiteCase:
    """One closed-loop run: target (preset name or .npz path), mode, run directory, and the
    extra `closed_loop` arguments shared by the suite."""

    name: str
    target: str
    mode: str
    model: str
    run_dir: str
    closed_loop_args: tuple[str, ...] = ()
    timeout_s: float = 1800.0
    settle: bool = True  # score the run settled (gran_eval.settle) after closed_loop


def expand_targets(items: list[str]) -> list[str]:
    """Directories -> their *.npz (sorted); .npz files and preset names stay as they are
    (gran_ddp.targets.expand_target_items; ValueError names a bad item)."""
    from gran_ddp.targets import expand_target_items
    return expand_target_items(items)


def target_label(target: str) -> str:
    """File stem of a .npz target, or the preset name."""
    return Path(target).stem if target.endswith(".npz") else target


def make_cases(model: str, targets: list[str], modes: list[str], out: Path,
               closed_loop_args: tuple[str, ...] = (), timeout_s: float = 1800.0,
               settle: bool = True) -> list[SuiteCase]:
    """The (target, mode) cases in target-major order; run directories OUT/runs/<t>__<mode>."""
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"--modes {bad}: allowed are {list(MODES)}")
    labels = [target_label(t) for t in targets]
    if len(set(labels)) != len(labels):
        raise ValueError(f"targets with the same name {labels}: give them distinct file names")
    return [SuiteCase(f"{lab}__{mode}", t, mode, str(Path(model).resolve()),
                      str((out / "runs" / f"{lab}__{mode}").resolve()), closed_loop_args,
                      timeout_s, settle)
            for t, lab in zip(targets, labels) for mode in modes]


def _case_result(case: SuiteCase, summary: dict[str, Any]) -> dict[str, Any]:
    """The suite's record of a finished case, from its summary.json (and report)."""
    rc = summary.get("suite_exit_code")
    res: dict[str, Any] = {"case": case.name, "target": case.target, "mode": case.mode,
                           "run_dir": case.run_dir, "exit_code": rc,
                           "success": bool(summary.get("success", rc == 0)),
                           "domain_id": summary.get("domain_id"),
                           "host": summary.get("suite_host"),
                           "wall_time_s": summary.get("wall_time_s")}
    if "failure" in summary:
        res["failure"] = summary["failure"]
    metrics = Path(case.run_dir) / "report" / "metrics.json"
    if metrics.is_file():
        res["metrics"] = json.loads(metrics.read_text())
    settled = Path(case.run_dir) / "report" / "settled.json"
    if settled.is_file():
        res["settled"] = json.loads(settled.read_text())
    elif "settle_error" in summary:
        res["settle_error"] = summary["settle_error"]
    return res


def run_case(case: SuiteCase) -> dict[str, Any]:
    """Run one case (a TaskEngine task: runs in a worker process); returns its result dict.

    Idempotent: a finished run (summary.json completed by the suite) is read, not repeated;
    a run directory left by a killed attempt is removed first.
    """
    from gran_common.ros_domain import DomainLease

    run_dir = Path(case.run_dir)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        done = json.loads(summary_path.read_text())
        if "suite_exit_code" in done:
            return _case_result(case, done)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = ["ros2", "run", "gran_eval", "closed_loop", "--model", case.model, "--target",
           case.target, "--mode", case.mode, "--out", str(run_dir), *case.closed_loop_args]
    with DomainLease() as lease:
        env = lease.env()
        env["PYTHONUNBUFFERED"] = "1"
        run_dir.mkdir(parents=True)
        with open(run_dir / "suite_case.log", "w") as log:
            try:
                proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                      timeout=case.timeout_s)
                rc: int | None = proc.returncode
            except subprocess.TimeoutExpired:
                rc = None
            settle_rc = None
            if case.settle and rc == 0 and (run_dir / "report" / "metrics.json").is_file():
                log.flush()  # the settled score: re-simulated offline (gran_eval.settle)
                try:
                    settle_rc = subprocess.run(
                        ["ros2", "run", "gran_eval", "settle", "--run", str(run_dir)],
                        stdout=log, stderr=subprocess.STDOUT, env=env,
                        timeout=case.timeout_s).returncode
                except subprocess.TimeoutExpired:
                    settle_rc = "timeout"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
    else:  # closed_loop refused its arguments or was cut off by the timeout
        summary = {"success": False, "failure": "no summary.json (exit code "
                   f"{rc}; see {run_dir / 'suite_case.log'})"}
    summary.setdefault("domain_id", str(lease.domain_id))
    summary["suite_host"] = os.uname().nodename
    summary["suite_exit_code"] = rc
    if settle_rc not in (None, 0):
        summary["settle_error"] = (f"settle exited with {settle_rc}; see "
                                   f"{run_dir / 'suite_case.log'}")
    write_json_atomic(summary_path, summary)
    return _case_result(case, summary)


def write_results(out: Path, header: dict[str, Any], cases: list[SuiteCase],
                  results: dict[str, dict[str, Any]]) -> Path:
    """OUT/suite_results.json (atomic): the header, then every case in case order (a case
    without a result yet has status "pending")."""
    rows = [results.get(c.name, {"case": c.name, "target": c.target, "mode": c.mode,
                                 "run_dir": c.run_dir, "status": "pending"}) for c in cases]
    doc = {**header, "num_cases": len(cases), "num_done": len(results),
           "num_success": sum(bool(r.get("success")) for r in results.values()),
           "cases": rows}
    return write_json_atomic(out / RESULTS_FILE, doc)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="suite", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--targets", nargs="+", required=True,
                   help="target directories (their *.npz), .npz files or preset names")
    p.add_argument("--modes", nargs="+", default=list(MODES), help=f"of {list(MODES)}")
    p.add_argument("--out", required=True, help="suite directory (created or resumed)")
    add_engine_arguments(p, workers_help="cases at once: local processes, or the CPUs of the "
                         "private Ray instance")
    g = p.add_argument_group("passed to every closed_loop run")
    g.add_argument("--steps", type=int, default=None, help="controlled steps N")
    g.add_argument("--n-particles", type=int, default=None)
    g.add_argument("--max-iterations", type=int, default=None)
    g.add_argument("--no-evaluate", action="store_true")
    g.add_argument("--case-timeout", type=float, default=1800.0,
                   help="[s] per case (the run is then recorded as failed)")
    p.add_argument("--no-settle", action="store_true",
                   help="skip the settled score (gran_eval settle) after each run")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; 0 when every case succeeded, 1 when one failed, 2 on bad arguments."""
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    extra: list[str] = []
    for flag, value in (("--steps", args.steps), ("--n-particles", args.n_particles),
                        ("--max-iterations", args.max_iterations)):
        if value is not None:
            extra += [flag, str(value)]
    if args.no_evaluate:
        extra.append("--no-evaluate")
    try:
        if not (Path(args.model) / "metadata.json").is_file():
            raise ValueError(f"--model {args.model}: no metadata.json there")
        targets = expand_targets(args.targets)
        cases = make_cases(args.model, targets, args.modes, out, tuple(extra),
                           args.case_timeout, settle=not (args.no_settle or args.no_evaluate))
        engine = engine_from_args(args)
    except (ValueError, EngineError) as err:
        print(f"suite: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    header = {"model": str(Path(args.model).resolve()), "targets": targets,
              "modes": list(args.modes), "engine": args.engine,
              "closed_loop_args": extra}
    results: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    write_results(out, header, cases, results)
    try:
        for index, result in engine.map_unordered(run_case, cases):
            results[cases[index].name] = result
            write_results(out, header, cases, results)
            print(f"suite: {len(results)}/{len(cases)} {cases[index].name}: "
                  f"{'ok' if result['success'] else 'FAILED'}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print("suite: interrupted; finished cases are kept, run again to resume",
              file=sys.stderr)
        return 130
    finally:
        engine.close()
    header["wall_time_s"] = round(time.monotonic() - t0, 1)
    path = write_results(out, header, cases, results)
    ok = sum(r["success"] for r in results.values())
    print(json.dumps({"results": str(path), "cases": len(cases), "success": ok}))
    return 0 if ok == len(cases) else 1


if __name__ == "__main__":
    sys.exit(main())
