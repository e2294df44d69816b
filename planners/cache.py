"""On-disk cache of OMPL plans, one `.npz` file per key.

The key is the SHA-256 of a canonical JSON record of every input that can
change the answer: start, goal, obstacles, bounds (floats written with
`float.hex`, so they are exact), every `PlannerSettings` field except
`max_wall_s` (the safety net never changes a returned path), the seed, the
installed OMPL version and `SCHEMA_VERSION`. Obstacles are sorted, because
the answer does not depend on their order.

Failures are cached like successes (a `no_path` is as deterministic as a
path) except `timeout`, which depends on the machine's speed.

Files are written to a temporary name in the same directory and moved into
place with `os.replace` (`bivo_jax.io.atomic_write`), so concurrent writers (pool workers, parallel
sweeps) never leave a half-written entry; the last writer wins, and all
writers write the same bytes. A hit returns the stored float64 array, bit for
bit. Entries are verified as they are read (each zip member's CRC-32, the
shapes); a corrupt entry is named in a warning, removed and planned again.

Directory: the `directory` argument, else `$BIVO_CACHE_DIR`, else
`~/.cache/bivo_jax/plans`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

from bivo_jax.io import atomic_write
from bivo_jax.scene import Box, Sphere
from planners.settings import PlannerSettings, PlanResult

# Bump whenever planners/ changes what a given input plans to (validity
# semantics, seeding, simplification, the motion resolution...).
SCHEMA_VERSION = 1

# PlannerSettings fields that cannot change a returned answer.
_IGNORED_SETTINGS = ("max_wall_s",)


def default_cache_dir() -> Path:
    env = os.environ.get("BIVO_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "bivo_jax" / "plans"


def _hex3(name: str, value) -> list[str]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} = {value!r}: must be three finite numbers (x, y, z) in metres")
    return [float(v).hex() for v in arr]


def _obstacle_record(ob) -> list:
    if isinstance(ob, Box):
        return ["box", _hex3("center", ob.center), _hex3("half_extents", ob.half_extents)]
    if isinstance(ob, Sphere):
        return ["sphere", _hex3("center", ob.center), float(ob.radius).hex()]
    raise TypeError(f"obstacle {ob!r}: must be a bivo_jax.scene.Box or Sphere")


def plan_key(start, goal, obstacles, bounds_low, bounds_high, settings: PlannerSettings, seed: int) -> str:
    """SHA-256 hex digest identifying one OMPL plan request."""
    fields = {k: v for k, v in dataclasses.asdict(settings).items() if k not in _IGNORED_SETTINGS}
    fields = {k: (float(v).hex() if isinstance(v, float) else v) for k, v in fields.items()}
    record = {
        "schema": SCHEMA_VERSION,
        "ompl": importlib.metadata.version("ompl"),
        "start": _hex3("start", start),
        "goal": _hex3("goal", goal),
        "obstacles": sorted((_obstacle_record(o) for o in obstacles), key=json.dumps),
        "bounds": [_hex3("bounds_low", bounds_low), _hex3("bounds_high", bounds_high)],
        "settings": fields,
        "seed": int(seed),
    }
    text = json.dumps(record, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class PlanCache:
    """Plans on disk, keyed by `plan_key`. Counts `hits`, `misses`, `writes` and `corrupt` entries."""

    def __init__(self, directory: str | os.PathLike | None = None):
        self.directory = Path(directory).expanduser() if directory is not None else default_cache_dir()
        self.hits = 0
        self.misses = 0
        self.writes = 0
        self.corrupt = 0

    def __repr__(self) -> str:
        return f"PlanCache({str(self.directory)!r}, hits={self.hits}, misses={self.misses}, writes={self.writes})"

    key = staticmethod(plan_key)

    def _file(self, key: str) -> Path:
        if len(key) != 64 or any(ch not in "0123456789abcdef" for ch in key):
            raise ValueError(f"key = {key!r}: must be a SHA-256 hex digest")
        return self.directory / key[:2] / f"{key}.npz"

    def get(self, key: str) -> PlanResult | None:
        """The stored answer with cache_hit=True, or None (a missing or corrupt entry).

        An entry is verified as it is read: the CRC-32 of each member of the `.npz`
        (a zip file) and the shape of what it holds. A corrupt one is named in a
        `RuntimeWarning`, counted in `corrupt` and removed, so that it is planned and
        stored again.
        """
        path = self._file(key)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                points = np.array(data["path"], dtype=np.float64)
            result = PlanResult(
                path=points.reshape(-1, 3),
                status=meta["status"],
                wall_s=float(meta["wall_s"]),
                planner=meta["planner"],
                iterations=int(meta["iterations"]),
                motion_checks=int(meta.get("motion_checks", 0)),
                cache_hit=True,
                message=meta["message"],
            )
        except FileNotFoundError:
            self.misses += 1
            return None
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            self.misses += 1
            self.corrupt += 1
            warnings.warn(f"{path}: corrupt plan-cache entry ({type(exc).__name__}: {exc}); planning it again",
                          RuntimeWarning, stacklevel=2)
            path.unlink(missing_ok=True)
            return None
        self.hits += 1
        return result

    def put(self, key: str, result: PlanResult) -> bool:
        """Store `result` atomically; returns False (storing nothing) for a timeout."""
        if result.status == "timeout":
            return False
        meta = {
            "status": result.status,
            "wall_s": float(result.wall_s),
            "planner": result.planner,
            "iterations": int(result.iterations),
            "motion_checks": int(result.motion_checks),
            "message": result.message,
        }

        def write(tmp: Path):
            with open(tmp, "wb") as f:
                np.savez(f, path=np.asarray(result.path, dtype=np.float64), meta=np.array(json.dumps(meta)))

        atomic_write(self._file(key), write, make_parents=True)
        self.writes += 1
        return True
