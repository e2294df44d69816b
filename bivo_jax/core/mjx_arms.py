"""The volumetric arm model: instrument shafts through a remote centre of motion, in MJX.

`MjxArms` is an `arms.ArmModel` (docs/arms.md). Each tool tip the planned, velocity-warped
motion puts somewhere becomes joint values by the closed-form RCM inverse kinematics
(`rcm.rcm_ik`); every `sample_every` ticks MuJoCo MJX places the shafts there
(`mjx.kinematics`) and collides them with each other and with the environment geoms of
the MJCF (`mjx.collision`), inside the jitted, vmapped loop.

| sample column            | what it counts (one trial)                                              |
|--------------------------|-------------------------------------------------------------------------|
| `shaft_collisions`       | shaft–shaft collision episodes: onsets of the two capsules touching     |
| `shaft_env_collisions`   | shaft–environment episodes (table, bowl), each arm's onsets, summed     |
| `min_shaft_separation_m` | the smallest surface distance between the shafts (negative: overlap)    |
| `unreachable_samples`    | samples with a tip outside its arm's joint ranges (the IK is still exact) |

Episodes are counted on the samples, as the point metrics are on ticks (docs/model.md §8):
a contact shorter than `sample_every` ticks can fall between two samples
(docs/arms.md says how the default was chosen and checked).

The rules see the arms through `separation`: with `prediction = "point"` it is the tool
tips' distance (the rules, and so the point metrics, are the point model's: this model only
adds the volumetric columns); with `"capsule"` it is the distance between the two shafts'
axes inside the ports, the segments [port, tip] at the same instant (`rcm.segment_distance`),
so prediction, e-stop and hold see the shafts. Points of [port, tip] move no more than the tip
does, so the search's Lipschitz bound (2·S0 per tick, `predict`) still holds.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .arms import PointArms
from .geometry import norm
from .rcm import rcm_ik, segment_distance, within_ranges

DEFAULT_MJCF = Path(__file__).resolve().parents[1] / "assets" / "psm_pair.xml"
PREDICTIONS = ("point", "capsule")
DEFAULT_SAMPLE_EVERY = 10  # ticks (5 ms at τ = 0.5 ms); docs/arms.md: the measurement behind it
JOINTS = ("yaw", "pitch", "insertion")


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["mx", "d0"],
                   meta_fields=["ports", "q_lo", "q_hi", "prediction", "sample_every", "qpos_adr", "shaft_contacts",
                                "env_contacts"])
@dataclasses.dataclass(frozen=True)
class MjxArms:
    """Two RCM arms of an MJCF model, measured in MJX (a pytree: the MJX model is traced data).

    mx, d0: the `mjx.Model` and a `mjx.Data` to fill (qpos is written, the rest recomputed).
    ports: (2, 3) the RCMs, m. q_lo, q_hi: (2, 3) joint ranges (yaw, pitch, insertion); all three
    static tuples, so that they are exact constants in the simulation's precision.
    qpos_adr: (2, 3) static qpos addresses of each arm's joints.
    shaft_contacts: static indices of the contacts between the two shafts;
    env_contacts: per arm, static indices of its shaft's contacts with the environment.
    """

    mx: object
    d0: object
    ports: tuple = ()
    q_lo: tuple = ()
    q_hi: tuple = ()
    prediction: str = "point"
    sample_every: int = DEFAULT_SAMPLE_EVERY
    qpos_adr: tuple = ()
    shaft_contacts: tuple = ()
    env_contacts: tuple = ((), ())

    @property
    def point_tips(self) -> bool:
        return self.prediction == "point"

    # ---- what the rules see -------------------------------------------------------

    def separation(self, pos):
        if self.point_tips:
            return norm(pos[0] - pos[1])
        ports = jnp.asarray(self.ports, pos.dtype)
        return segment_distance(ports[0], pos[0], ports[1], pos[1])

    def tip_separation(self, pos):
        return norm(pos[0] - pos[1])

    def env_collision(self, pos, sp):  # the point metric (tool tip inside an obstacle) stays the point model's
        return PointArms().env_collision(pos, sp)

    def env_clearance(self, pos, sp):
        return PointArms().env_clearance(pos, sp)

    # ---- the volumetric samples ----------------------------------------------------

    def init_samples(self, dtype):
        i0 = jnp.asarray(0, jnp.int32)
        return {
            "shaft_collisions": i0,
            "shaft_env_collisions": i0,
            "min_shaft_separation_m": jnp.asarray(jnp.inf, dtype),
            "unreachable_samples": i0,
            "_in_shaft": jnp.asarray(False),
            "_in_env": jnp.zeros(2, bool),
            "_next": i0,  # the clock of the next sample
        }

    def next_sample(self, samples):
        return samples["_next"]

    def joints(self, pos):
        """(2, 3) joint values of the tips at `pos`, and (2,) whether each is reachable."""
        c = lambda v: jnp.asarray(v, pos.dtype)
        q = jax.vmap(rcm_ik)(c(self.ports), pos)
        return q, within_ranges(q, c(self.q_lo), c(self.q_hi))

    def solve_ik(self, tips) -> np.ndarray:
        """Host-side IK of tips (..., 2, 3) -> joint values (..., 2, 3) (yaw, pitch, insertion);
        raises ValueError naming the first unreachable tip, its arm and the joint out of range."""
        tips = np.asarray(tips, float)
        q = np.asarray(jax.vmap(jax.vmap(lambda p, t: rcm_ik(p, t)))(
            np.broadcast_to(np.asarray(self.ports), tips.shape), tips.reshape(-1, 2, 3))).reshape(tips.shape)
        lo, hi = np.asarray(self.q_lo), np.asarray(self.q_hi)
        bad = (q < lo) | (q > hi)
        if bad.any():
            idx = np.argwhere(bad)[0]
            *rest, arm, j = idx
            tip = tips[(*rest, arm)]
            raise ValueError(f"tip {np.round(tip, 4).tolist()} of arm {arm + 1} is unreachable: {JOINTS[j]} "
                             f"{q[tuple(idx)]:.4g} outside [{lo[arm, j]:.4g}, {hi[arm, j]:.4g}] "
                             f"(port {list(self.ports[arm])})")
        return q

    def distances(self, pos):
        """Surface distances (shaft–shaft, (2,) each shaft to the environment), m, from MJX,
        and (2,) whether each tip is reachable."""
        from mujoco import mjx

        q, ok = self.joints(pos)
        qpos = self.d0.qpos.at[np.asarray(self.qpos_adr).reshape(-1)].set(q.reshape(-1).astype(self.d0.qpos.dtype))
        d = mjx.collision(self.mx, mjx.kinematics(self.mx, self.d0.replace(qpos=qpos)))
        dist = d._impl.contact.dist  # MJX 4.2 keeps the contacts on its JAX implementation's data
        big = jnp.asarray(jnp.inf, dist.dtype)
        shaft = jnp.min(dist[np.asarray(self.shaft_contacts, int)], initial=big)
        env = jnp.stack([jnp.min(dist[np.asarray(c, int)], initial=big) for c in self.env_contacts])
        return shaft, env, ok

    def sample(self, samples, pos, t):
        shaft, env, ok = self.distances(pos)
        dtype = samples["min_shaft_separation_m"].dtype
        touching, env_touching = shaft < 0, env < 0
        return {
            "shaft_collisions": samples["shaft_collisions"] + (touching & ~samples["_in_shaft"]),
            "shaft_env_collisions": samples["shaft_env_collisions"] + jnp.sum(env_touching & ~samples["_in_env"], dtype=jnp.int32),
            "min_shaft_separation_m": jnp.minimum(samples["min_shaft_separation_m"], shaft.astype(dtype)),
            "unreachable_samples": samples["unreachable_samples"] + ~jnp.all(ok),
            "_in_shaft": touching,
            "_in_env": env_touching,
            "_next": (t + self.sample_every).astype(jnp.int32),
        }

    # ---- building one ----------------------------------------------------------------

    @staticmethod
    def load(file: Optional[str | Path] = None, ports: Optional[Sequence[Sequence[float]]] = None,
             prediction: str = "point", sample_every: int = DEFAULT_SAMPLE_EVERY) -> "MjxArms":
        """The arm model of an MJCF file (default: the shipped `assets/psm_pair.xml`).

        The file names each arm's joints psm1_yaw, psm1_pitch, psm1_insertion (psm2_*: arm 2),
        its shaft geom psm1_shaft / psm2_shaft and its RCM body psm1_port / psm2_port; every
        other geom that collides with a shaft is environment. ports: (2, 3) RCM positions
        that replace the port bodies' (None: the file's). Raises ValueError naming what is
        missing or wrong."""
        import mujoco
        from mujoco import mjx

        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction = {prediction!r}: must be one of {', '.join(PREDICTIONS)}")
        if isinstance(sample_every, bool) or not isinstance(sample_every, int) or sample_every < 1:
            raise ValueError(f"sample_every = {sample_every!r}: must be an integer >= 1 (ticks)")
        path = Path(file) if file is not None else DEFAULT_MJCF
        try:
            m = mujoco.MjModel.from_xml_path(str(path))
        except Exception as exc:  # MuJoCo's own parse errors say where the file is wrong
            raise ValueError(f"file = {str(path)!r}: not a loadable MJCF model ({' '.join(str(exc).split())})") from None

        def named(kind, name):
            try:
                return getattr(m, kind)(name)
            except KeyError:
                raise ValueError(f"file = {str(path)!r}: no {kind} named {name!r} (docs/arms.md)") from None

        adr, lo, hi = [], [], []
        for a in (1, 2):
            row_adr, row_lo, row_hi = [], [], []
            for j in JOINTS:
                jt = named("joint", f"psm{a}_{j}")
                row_adr.append(int(jt.qposadr[0]))
                rng = jt.range if m.jnt_limited[jt.id] else np.array([-np.inf, np.inf])
                row_lo.append(float(rng[0]))
                row_hi.append(float(rng[1]))
            adr.append(tuple(row_adr))
            lo.append(row_lo)
            hi.append(row_hi)
        if ports is not None:
            arr = np.asarray(ports, dtype=float)
            if arr.shape != (2, 3) or not np.all(np.isfinite(arr)):
                raise ValueError(f"ports = {ports!r}: must be two points [[x, y, z], [x, y, z]] in metres")
            for a in (1, 2):
                m.body_pos[named("body", f"psm{a}_port").id] = arr[a - 1]
        port_bodies = [named("body", f"psm{a}_port").id for a in (1, 2)]
        shafts = [named("geom", f"psm{a}_shaft").id for a in (1, 2)]
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        port_pos = np.stack([d.xpos[b] for b in port_bodies])

        mx = mjx.put_model(m)
        d0 = mjx.make_data(mx)
        # the contacts' geom pairs: a static layout, so the jitted function that returns only them
        # compiles to constants (run eagerly, MJX's collision takes seconds op by op)
        pairs = np.asarray(jax.jit(lambda mx_, d_: mjx.collision(mx_, d_)._impl.contact.geom)(mx, d0))
        shaft_c = tuple(int(i) for i, (g1, g2) in enumerate(pairs) if {g1, g2} == set(shafts))
        env_c = tuple(tuple(int(i) for i, (g1, g2) in enumerate(pairs)
                            if (s in (g1, g2)) and not ({g1, g2} & (set(shafts) - {s})))
                      for s in shafts)
        if not shaft_c:
            raise ValueError(f"file = {str(path)!r}: psm1_shaft and psm2_shaft never collide (contype/conaffinity)")
        t = lambda v: tuple(tuple(float(x) for x in row) for row in np.asarray(v, float))
        return MjxArms(mx=mx, d0=d0, ports=t(port_pos), q_lo=t(lo), q_hi=t(hi), prediction=prediction,
                       sample_every=sample_every, qpos_adr=tuple(adr), shaft_contacts=shaft_c, env_contacts=env_c)
