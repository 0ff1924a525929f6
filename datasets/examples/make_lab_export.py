"""Make the importer example: a lab-style CSV export of one bundled trial.

    .venv/bin/python datasets/examples/make_lab_export.py

writes ``lab_export.csv`` (and ``lab_export.truth.json``) beside this file from
``datasets/bundled/dataset`` trial ``P01_I_p90``, the way a lab acquisition
system would export it: a banner line, lab units (ms, deg, N*m, mm), the
draw-wires on a separate DAQ whose clock is late by a known delay, and on that
DAQ a copy of the R2 encoder (the sync channel the importer aligns with).
``lab_mapping.toml`` maps it back to the schema.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
BUNDLED = HERE.parent / "bundled"
TRIAL = "P01_I_p90"
EXTRA_DAQ_DELAY_S = 0.017       # the DAQ's clock offset added on top of the bundled draw-wire delay


def main() -> None:
    from coexos_id.data import datasets
    from coexos_id.model import names
    ds = datasets.load(BUNDLED / "dataset")
    tr = ds.trial(TRIAL)
    truth = json.loads((BUNDLED / "truth.json").read_text())
    dw_delay = truth["trials"][TRIAL]["delays_s"]["draw_wire"]
    total = dw_delay + EXTRA_DAQ_DELAY_S
    t = tr.time_s
    late = lambda x, tau: np.interp(t - tau, t, x)
    header = (["Time [ms]"] + [f"Enc {j} [deg]" for j in names.ACTIVE_JOINTS]
              + [f"Torque {j} [Nm]" for j in names.ACTIVE_JOINTS]
              + ["DW1 [mm]", "DW2 [mm]", "DW3 [mm]", "DAQ sync R2 [deg]"])
    cols = ([t * 1e3] + [np.degrees(tr.angles_rad[:, i]) for i in range(5)]
            + [tr.torques_nm[:, i] for i in range(5)]
            + [late(tr.d_m[:, k], EXTRA_DAQ_DELAY_S) * 1e3 for k in range(3)]
            + [np.degrees(late(tr.angles_rad[:, 1], total))])
    rows = np.column_stack(cols)
    lines = [f"# Lab system export, trial {TRIAL} (synthetic: made by datasets/examples/make_lab_export.py)",
             ",".join(header)]
    lines += [",".join(f"{v:.5f}" for v in r) for r in rows]
    (HERE / "lab_export.csv").write_text("\n".join(lines) + "\n")
    doc = {"source": f"datasets/bundled/dataset trial {TRIAL}", "daq_delay_s": total,
           "note": "delay of the DAQ stream (draw-wires) behind the encoders: the bundled draw-wire delay "
                   f"({dw_delay * 1e3:.3f} ms) plus the DAQ clock offset added here ({EXTRA_DAQ_DELAY_S * 1e3:.1f} ms)"}
    (HERE / "lab_export.truth.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {HERE / 'lab_export.csv'} ({rows.shape[0]} rows), DAQ delay {total * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
