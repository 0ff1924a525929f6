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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--warm", action="store_true", help="use the normal persistent compile cache")
    ap.add_argument("--keep", action="store_true", help="keep the output directory (printed)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="coexos-demo-bench-"))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if not a.warm:
        env["COEXOS_JAX_CACHE"] = str(work / "jax_cache")
    out = work / "demo"
    load0 = os.getloadavg()
    print(f"machine: {machine()}")
    print(f"load average before (1/5/15 min): {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}")
    print(f"compile cache: {'warm (persistent)' if a.warm else 'cold (empty: ' + env['COEXOS_JAX_CACHE'] + ')'}")
    print(f"running: coexos-id demo --out {out}", flush=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "coexos_id.cli", "demo", "--out", str(out)], cwd=ROOT, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    load1 = os.getloadavg()
    print(proc.stdout)
    if proc.returncode != 0:
        print(f"demo failed with exit code {proc.returncode}", file=sys.stderr)
        return proc.returncode
    timing = json.loads((out / "timing.json").read_text())
    print(f"{'stage':28s} {'wall [s]':>9s}")
    for k, v in timing["stages_s"].items():
        print(f"{k:28s} {v:9.1f}")
    print(f"{'demo (its own clock)':28s} {timing['total_s']:9.1f}")
    print(f"{'process (wall)':28s} {wall:9.1f}   goal {GOAL_S:.0f} s: {'MET' if wall <= GOAL_S else 'NOT MET'}")
    print(f"{'process (CPU, user+sys)':28s} {cpu:9.1f}")
    print(f"load average after (1/5/15 min): {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}")
    covered = [p for p in timing.get("parameters", []) if p.get("covered") is not None]
    print(f"fit: {timing.get('fit_iterations')} iterations; truth inside the 95 % interval for "
          f"{sum(p['covered'] for p in covered)} of {len(covered)} parameters")
    if a.json:
        a.json.write_text(json.dumps({"machine": machine(), "load_before": load0, "load_after": load1,
                                      "cold_cache": not a.warm, "wall_s": wall, "cpu_s": cpu,
                                      "goal_s": GOAL_S, **timing}, indent=1))
    if a.keep:
        print(f"outputs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
