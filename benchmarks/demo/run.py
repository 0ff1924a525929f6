"""Wall time of ``coexos-id demo`` per stage, against the 5-minute goal (issue 7).

Runs the demo as a user would (``python -m coexos_id.cli demo --out DIR``) in a fresh output
directory and, by default, with an empty temporary JAX compile cache (``COEXOS_JAX_CACHE``), so the
figure includes every compile -- what a newcomer's first run costs. The demo writes its stage
times to ``DIR/timing.json``; this script prints them beside the process's own wall and CPU time,
the machine (CPU model, cores) and its load before and after (``os.getloadavg``: on a shared
machine other people's work slows the demo down, so the load goes with the figure).

    .venv/bin/python benchmarks/demo/run.py                 # cold cache (the goal's case)
    .venv/bin/python benchmarks/demo/run.py --warm          # the persistent cache of ~/.cache/coexos-id/jax
    .venv/bin/python benchmarks/demo/run.py --json out.json # also write the figures
    .venv/bin/python benchmarks/demo/run.py --baseline dc79bb9   # that revision's demo, then this one's
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GOAL_S = 300.0


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}"


def run_demo(tree: Path, work: Path, warm: bool) -> dict:
    """``coexos-id demo`` of the source tree ``tree`` (this checkout, or a baseline's worktree) in a
    subprocess: its output, stage times (``timing.json``), the process's wall and CPU time, the load."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(tree))
    if not warm:
        env["COEXOS_JAX_CACHE"] = str(work / "jax_cache")
    out = work / "demo"
    load0 = os.getloadavg()
    print(f"running: coexos-id demo --out {out}  (source: {tree})", flush=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "coexos_id.cli", "demo", "--out", str(out)], cwd=tree, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(proc.stdout)
    if proc.returncode != 0:
        raise SystemExit(f"demo of {tree} failed with exit code {proc.returncode}")
    timing = json.loads((out / "timing.json").read_text())
    return {"source": str(tree), "load_before": load0, "load_after": os.getloadavg(), "cold_cache": not warm,
            "wall_s": wall, "cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), **timing}


def baseline_tree(rev: str, work: Path) -> Path:
    """A worktree of ``rev`` (with this checkout's compiled native library, which its import may want)."""
    tree = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                   stdout=subprocess.DEVNULL)
    lib = ROOT / "coexos_id" / "physics" / "native" / "libcoexos_physics.so"
    if lib.exists() and (tree / "coexos_id" / "physics" / "native").is_dir():
        shutil.copy2(lib, tree / "coexos_id" / "physics" / "native" / lib.name)
    return tree


def report(fig: dict) -> None:
    print(f"{'stage':28s} {'wall [s]':>9s}")
    for k, v in fig["stages_s"].items():
        print(f"{k:28s} {v:9.1f}")
    print(f"{'demo (its own clock)':28s} {fig['total_s']:9.1f}")
    print(f"{'process (wall)':28s} {fig['wall_s']:9.1f}   goal {GOAL_S:.0f} s: "
          f"{'MET' if fig['wall_s'] <= GOAL_S else 'NOT MET'}")
    print(f"{'process (CPU, user+sys)':28s} {fig['cpu_s']:9.1f}")
    lb, la = fig["load_before"], fig["load_after"]
    print(f"load average before / after (1 min): {lb[0]:.2f} / {la[0]:.2f}")
    covered = [p for p in fig.get("parameters", []) if p.get("covered") is not None]
    print(f"fit: {fig.get('fit_iterations')} iterations; truth inside the 95 % interval for "
          f"{sum(p['covered'] for p in covered)} of {len(covered)} parameters")


def fit_stage(fig: dict) -> float:
    return next(v for k, v in fig["stages_s"].items() if k.startswith("fit"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--warm", action="store_true", help="use the normal persistent compile cache")
    ap.add_argument("--keep", action="store_true", help="keep the output directory (printed)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="first run the demo of this git revision (a temporary worktree), then this checkout's, "
                         "and print the ratio of their fit stages (same machine, one after the other)")
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="coexos-demo-bench-"))
    print(f"machine: {machine()}")
    figures = {}
    try:
        if a.baseline:
            (work / "base").mkdir()
            figures["baseline"] = run_demo(baseline_tree(a.baseline, work), work / "base", a.warm)
            report(figures["baseline"])
        (work / "this").mkdir()
        figures["this"] = run_demo(ROOT, work / "this", a.warm)
        report(figures["this"])
        if a.baseline:
            ratio = fit_stage(figures["baseline"]) / fit_stage(figures["this"])
            print(f"fit stage: baseline {a.baseline} {fit_stage(figures['baseline']):.1f} s, this checkout "
                  f"{fit_stage(figures['this']):.1f} s: {ratio:.1f}x faster")
            figures["fit_speedup"] = ratio
    finally:
        if a.baseline and (work / "baseline").exists():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(work / "baseline")],
                           check=False)
    if a.json:
        a.json.write_text(json.dumps({"machine": machine(), "goal_s": GOAL_S, **figures}, indent=1))
    if a.keep:
        print(f"outputs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
