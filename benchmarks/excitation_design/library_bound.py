"""How narrow smooth information can make the worst interval: every candidate at once (issue 21).

The design library (``design/candidates.py``) and, beside it, oscillation blocks of elevation, humeral
rotation and plane (+-1, 2.5, 5 deg; 12, 8, 6 reversal pairs at the comfort limit's speed) under
conditions I, III and IV.  For each: its information at the prior's mean on the recipe's patient
parameters (``design.information.trial_information``) at the fit's difference step and at a third of
it, and the smoothness screen the designer applies (``information.step_sensitivity``).  Printed: the
candidates left out as rough, the paper's 60 s, the designs of 60 s from the library and from the
library with the oscillations for the criteria A, D, W (the largest relative variance: the worst width)
and M (the mean relative sd: the mean width), and then the widths with *every* smooth candidate at
once, whatever its duration: the most a design from these blocks can reach.  The informations are
kept in ``--out DIR`` (``infos.npz``, ``infos.json``) and read back with ``--reuse``.

    .venv/bin/python benchmarks/excitation_design/library_bound.py --out /tmp/bound          # ~20 min, 2 cores
    .venv/bin/python benchmarks/excitation_design/library_bound.py --out /tmp/bound --reuse
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine_info import describe  # noqa: E402
RECIPE = Path(__file__).with_name("recipe.toml")
BUDGET_S = 60.0
OSCILLATIONS = ((1.0, 12), (2.5, 8), (5.0, 6))      # (amplitude [deg], reversal pairs)


def oscillation(cond: str, joint: str, amp_deg: float, cycles: int, peak_deg: float = 90.0):
    """Rise to ``peak_deg``, then ``cycles`` swings of ``joint`` by +-``amp_deg`` about its pose at the speed
    whose minimum-jerk peak acceleration (5.77 v^2 / amplitude) is 95 % of the 200 deg/s^2 comfort limit."""
    from coexos_id.design import candidates as blocks
    from coexos_id.experiments.session_plan import Move, Pose, SessionTrial
    speed = 0.95 * (200.0 * amp_deg / 5.77) ** 0.5
    centre = {"elevation_deg": peak_deg, "rotation_deg": 0.0, "plane_deg": 90.0}[joint]
    moves = blocks._rise(peak_deg, 30.0) + [Move(((joint, centre + a),), speed, 0.0)
                                           for a in (amp_deg, -amp_deg) * cycles]
    moves.append(Move(((joint, centre),), speed, blocks.HOLD_S))
    locked, strapped = blocks.CONDITIONS[cond]
    return SessionTrial(f"{cond}-osc-{joint.split('_')[0]}-{amp_deg:g}x{cycles}", locked, strapped,
                        Pose(plane_deg=90.0, elbow_deg=180.0), tuple(moves), blocks.SETTLE_S)


def compute(out: Path) -> None:
    from coexos_id.design import candidates as blocks
    from coexos_id.design import information
    from coexos_id.design import prior as dprior
    from coexos_id.experiments import session_plan
    from coexos_id.identify.config import PARTICIPANT_PREFIXES, FitConfig, select_names
    from coexos_id.physics.sim import Simulator
    cfg = FitConfig.load(RECIPE)
    names = select_names(cfg.participant, PARTICIPANT_PREFIXES, "participant")
    prior, prior_std = dprior.population_prior(names)
    cands = blocks.library() + [oscillation(c, j, a, n) for c in ("I", "III", "IV")
                                for j in ("elevation_deg", "rotation_deg", "plane_deg") for a, n in OSCILLATIONS]
    paper = session_plan.paper_protocol(BUDGET_S)
    sim = Simulator("right", "male", cfg.substeps, timestep=cfg.timestep_s)
    t0 = time.perf_counter()
    arrs = {"P": information.relative_prior_precision(names, prior, prior_std),
            "h": np.stack(information.trial_information(cands, prior, cfg, sim)),
            "paper": np.stack(information.trial_information(paper.trials, prior, cfg, sim))}
    arrs["small"] = np.stack(information.trial_information(
        cands, prior, dataclasses.replace(cfg, fd_step=cfg.fd_step / information.SMOOTHNESS_STEP_DIVISOR), sim))
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "infos.npz", **arrs)
    (out / "infos.json").write_text(json.dumps({
        "names": list(names), "ids": [t.id for t in cands], "durations_s": [t.duration_s for t in cands],
        "machine": describe(), "wall_time_s": time.perf_counter() - t0}, indent=1))


def criterion(F: np.ndarray, objective: str) -> float:
    """``information.criterion``, and W: the largest relative variance; M: the mean relative sd."""
    from coexos_id.design import information
    if objective in information.CRITERIA:
        return information.criterion(F, objective)
    sd2 = np.clip(np.diag(np.linalg.pinv(F, hermitian=True)), 0.0, None)
    return float(sd2.max() if objective == "W" else np.sqrt(sd2).mean())


def report(out: Path) -> None:
    from coexos_id.design import information, search
    arrs = np.load(out / "infos.npz")
    meta = json.loads((out / "infos.json").read_text())
    ids, dur, names = meta["ids"], np.array(meta["durations_s"]), meta["names"]
    P = np.diag(arrs["P"])
    width = lambda F: 2 * information.Z95 * np.sqrt(np.clip(np.diag(np.linalg.pinv(F, hermitian=True)), 0, None))
    short = lambda j: names[j].split(".", 1)[1]
    factor = [information.step_sensitivity(a, b) for a, b in zip(arrs["h"], arrs["small"])]
    smooth = [i for i, f in enumerate(factor) if f <= information.SMOOTHNESS_FACTOR]
    print(f"informations: {meta['machine']}, {meta['wall_time_s']:.0f} s")
    print("left out as rough:", ", ".join(f"{ids[i]} {factor[i]:.1f}x" for i in range(len(ids)) if i not in smooth))
    wp = width(P + arrs["paper"].sum(0))
    print(f"paper's {BUDGET_S:g} s: worst {wp.max():.3f} ({short(int(wp.argmax()))}), mean {wp.mean():.3f}")
    search_criterion = search.criterion
    search.criterion = criterion
    try:
        for label, pool in (("library", [i for i in smooth if "-osc-" not in ids[i]]), ("library + oscillations", smooth)):
            for obj in ("A", "D", "W", "M"):
                chosen = search.choose([[arrs["h"][i] for i in pool]], dur[pool], BUDGET_S, arrs["P"], obj)
                w = width(P + sum(arrs["h"][pool[k]] for k in chosen))
                print(f"{label:24s} {obj}: worst {w.max():.3f} mean {w.mean():.3f}, ratios {wp.max() / w.max():.2f}x "
                      f"{wp.mean() / w.mean():.2f}x: {', '.join(ids[pool[k]] for k in chosen)}")
    finally:
        search.criterion = search_criterion
    w = width(P + arrs["h"][smooth].sum(0))
    print(f"every smooth candidate at once ({len(smooth)}, {dur[smooth].sum():.0f} s): worst {w.max():.3f} "
          f"({short(int(w.argmax()))}), mean {w.mean():.3f}; ratios {wp.max() / w.max():.2f}x {wp.mean() / w.mean():.2f}x")
    j = int(wp.argmax())
    rate = sorted(((arrs["h"][i][j, j] / dur[i], i) for i in range(len(ids))), reverse=True)[:6]
    print(f"most information per second on {short(j)}:",
          ", ".join(f"{ids[i]} {r:.3g}/s ({factor[i]:.1f}x)" for r, i in rate))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder of infos.npz / infos.json")
    ap.add_argument("--reuse", action="store_true", help="report from the informations in --out")
    args = ap.parse_args(argv)
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    if not args.reuse:
        compute(args.out)
    report(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
