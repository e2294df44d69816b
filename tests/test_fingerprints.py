"""Row fingerprints of fixed cells: a change not meant to change behaviour leaves them.

Every model on pick-and-place and the VO framework on every stress scenario, seed 0,
float64 on the CPU. Each row is hashed over every column but the host timing
(`planning_time_s`), floats rounded to 12 significant digits (so that a last-bit
difference in a float a host computes with other vector instructions is not a change,
while any event, counter or tick is); the stored per-row hashes say which trials differ.

A change meant to change rows regenerates them (`python tests/test_fingerprints.py`)
and says in its commit which rows changed and why. A parameter added at a default that
keeps today's rules adds a column and changes nothing else: the rows are compared over
the stored columns, and a column the store lacks must be a `Params` field at its default.
"""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bivo_jax.params import Params

STORE = Path(__file__).with_name("fingerprints.json")
N_TRIALS = 100
CELLS = {
    "vo/pick_and_place": {"model": "vo", "scenario": "pick_and_place"},
    "independent/pick_and_place": {"model": "independent", "scenario": "pick_and_place"},
    "hcsm/pick_and_place": {"model": "hcsm", "scenario": "pick_and_place"},
    "sequential/pick_and_place": {"model": "sequential", "scenario": "pick_and_place"},
    "vo/double_intersection": {"model": "vo", "scenario": "double_intersection"},
    "vo/common_goal": {"model": "vo", "scenario": "common_goal"},
    "vo/deadlock": {"model": "vo", "scenario": "deadlock"},
}
HOST_TIMINGS = ("planning_time_s",)


def row_hashes(rows: pd.DataFrame) -> list[str]:
    """One short hash per row over every column but host timings."""
    cols = [c for c in rows.columns if c not in HOST_TIMINGS]
    out = []
    for rec in rows[cols].itertuples(index=False):
        parts = []
        for v in rec:
            if isinstance(v, (float, np.floating)):
                parts.append(f"{float(v):.12g}")
            else:
                parts.append(str(v))
        out.append(hashlib.sha256("|".join(parts).encode()).hexdigest()[:16])
    return out


def cell_rows(name: str) -> pd.DataFrame:
    from bivo_jax.api import run_cell

    spec = {**CELLS[name], "seed": 0}
    return run_cell(spec, trial_range=(0, N_TRIALS), precision="float64", workers=1)


def fingerprint(name: str) -> dict:
    rows = cell_rows(name)
    hashes = row_hashes(rows)
    return {"columns": list(rows.columns), "cell": hashlib.sha256("".join(hashes).encode()).hexdigest(),
            "rows": hashes}


@pytest.fixture(scope="module")
def stored():
    return json.loads(STORE.read_text())


@pytest.mark.parametrize("name", list(CELLS))
def test_rows_match_their_fingerprints(name, stored):
    want = stored[name]
    rows = cell_rows(name)
    added = [c for c in rows.columns if c not in want["columns"]]
    assert [c for c in rows.columns if c in want["columns"]] == want["columns"]
    defaults = Params()
    assert all(hasattr(defaults, c) and (rows[c] == getattr(defaults, c)).all() for c in added), added
    got = row_hashes(rows[want["columns"]])
    differ = [i for i, (a, b) in enumerate(zip(got, want["rows"])) if a != b]
    assert not differ, f"{name}: {len(differ)} of {N_TRIALS} rows changed, trials {differ[:20]}"
    assert hashlib.sha256("".join(got).encode()).hexdigest() == want["cell"]


if __name__ == "__main__":
    names = sys.argv[1:] or list(CELLS)
    data = json.loads(STORE.read_text()) if STORE.exists() else {}
    for name in names:
        data[name] = fingerprint(name)
        print(name, data[name]["cell"][:16], flush=True)
    STORE.write_text(json.dumps(data, indent=1) + "\n")
