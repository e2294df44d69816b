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

With `actuated` (`load(actuated=True)`), the joints are position servos (the MJCF's `<position>`
actuators) whose targets are the IK's joint values, and `mjx.step` integrates them between
samples (`substeps` steps of `sample_every` · τ / `substeps` s, one a tick by default): the
volumetric columns measure the shafts where the simulated joints put them, and two more columns
say how far the simulated tips lag the planned ones (the rules still see the plan):

| sample column    | what it measures (one trial)                                                |
|------------------|-----------------------------------------------------------------------------|
| `tip_lag_max_m`  | the largest distance between a simulated tip and its planned one, m         |
| `tip_lag_mean_m` | that distance's mean over the samples and both arms, m                      |
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..params import Params
from .arms import PointArms
from .geometry import norm
from .rcm import rcm_fk, rcm_ik, segment_distance, within_ranges

DEFAULT_MJCF = Path(__file__).resolve().parents[1] / "assets" / "psm_pair.xml"
PREDICTIONS = ("point", "capsule")
DEFAULT_SAMPLE_EVERY = 10  # ticks (5 ms at τ = 0.5 ms); docs/arms.md: the measurement behind it
JOINTS = ("yaw", "pitch", "insertion")


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["mx", "d0", "mx_step", "d_step"],
                   meta_fields=["ports", "q_lo", "q_hi", "prediction", "sample_every", "qpos_adr", "shaft_contacts",
                                "env_contacts", "substeps", "ctrl_adr"])
@dataclasses.dataclass(frozen=True)
class MjxArms:
    """Two RCM arms of an MJCF model, measured in MJX (a pytree: the MJX model is traced data).

    mx, d0: the `mjx.Model` and a `mjx.Data` to fill (qpos is written, the rest recomputed).
    ports: (2, 3) the RCMs, m. q_lo, q_hi: (2, 3) joint ranges (yaw, pitch, insertion); all three
    static tuples, so that they are exact constants in the simulation's precision.
    qpos_adr: (2, 3) static qpos addresses of each arm's joints.
    shaft_contacts: static indices of the contacts between the two shafts;
    env_contacts: per arm, static indices of its shaft's contacts with the environment.
    mx_step, d_step: the `mjx.Model` that `mjx.step` integrates the servos with (no contacts or
    joint limits, its timestep sample_every · τ / substeps) and a `mjx.Data` of it; None
    unless actuated. substeps: `mjx.step` calls a sample (0: not actuated).
    ctrl_adr: (2, 3) static indices of each arm's joints' position actuators in ctrl.
    """

    mx: object
    d0: object
    mx_step: object = None
    d_step: object = None
    ports: tuple = ()
    q_lo: tuple = ()
    q_hi: tuple = ()
    prediction: str = "point"
    sample_every: int = DEFAULT_SAMPLE_EVERY
    qpos_adr: tuple = ()
    shaft_contacts: tuple = ()
    env_contacts: tuple = ((), ())
    substeps: int = 0
    ctrl_adr: tuple = ()

    @property
    def point_tips(self) -> bool:
        return self.prediction == "point"

    @property
    def actuated(self) -> bool:
        return self.substeps > 0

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
        samples = {
            "shaft_collisions": i0,
            "shaft_env_collisions": i0,
            "min_shaft_separation_m": jnp.asarray(jnp.inf, dtype),
            "unreachable_samples": i0,
            "_in_shaft": jnp.asarray(False),
            "_in_env": jnp.zeros(2, bool),
            "_next": i0,  # the clock of the next sample
        }
        if self.actuated:  # the servos' state at the last sample (the first one sets it)
            d = self.d_step
            samples.update({"tip_lag_max_m": jnp.asarray(0, dtype), "tip_lag_mean_m": jnp.asarray(0, dtype),
                            "_qpos": d.qpos, "_qvel": d.qvel, "_ctrl": d.ctrl, "_samples": i0})
        return samples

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
        and (2,) whether each tip is reachable, with the joints at the IK's values for `pos`."""
        q, ok = self.joints(pos)
        return (*self._collide(q), ok)

    def _collide(self, q):
        """Surface distances (shaft–shaft, (2,) each shaft to the environment), m, from MJX,
        with the joints at q (2, 3)."""
        from mujoco import mjx

        qpos = self.d0.qpos.at[np.asarray(self.qpos_adr).reshape(-1)].set(q.reshape(-1).astype(self.d0.qpos.dtype))
        d = mjx.collision(self.mx, mjx.kinematics(self.mx, self.d0.replace(qpos=qpos)))
        dist = d._impl.contact.dist  # MJX 4.2 keeps the contacts on its JAX implementation's data
        big = jnp.asarray(jnp.inf, dist.dtype)
        shaft = jnp.min(dist[np.asarray(self.shaft_contacts, int)], initial=big)
        env = jnp.stack([jnp.min(dist[np.asarray(c, int)], initial=big) for c in self.env_contacts])
        return shaft, env

    def servo(self, samples, target):
        """The servos' state (qpos, qvel, ctrl) at this sample: `substeps` `mjx.step`s from the
        last sample's, each toward the targets of its own start, linear in time from the last
        sample's targets to `target` (2, 3), the IK's joint values now. The first sample puts
        the joints at rest on their targets."""
        from mujoco import mjx

        d = self.d_step
        adr, ctrl_adr = np.asarray(self.qpos_adr).reshape(-1), np.asarray(self.ctrl_adr).reshape(-1)
        target = target.reshape(-1).astype(d.qpos.dtype)
        ctrl = samples["_ctrl"].at[ctrl_adr].set(target)
        first = samples["_samples"] == 0
        qpos = jnp.where(first, samples["_qpos"].at[adr].set(target), samples["_qpos"])  # qvel starts at 0
        last = jnp.where(first, ctrl, samples["_ctrl"])

        def substep(i, d_):
            w = jnp.asarray(i, d.qpos.dtype) / self.substeps
            new = mjx.step(self.mx_step, d_.replace(ctrl=last + w * (ctrl - last)))
            return jax.tree.map(lambda n, o: n.astype(o.dtype), new, d_)  # a float32 model stays so under x64

        d = jax.lax.fori_loop(0, self.substeps, substep, d.replace(qpos=qpos, qvel=samples["_qvel"]))
        return d.qpos, d.qvel, ctrl

    def sample(self, samples, pos, t):
        q, ok = self.joints(pos)
        dtype = samples["min_shaft_separation_m"].dtype
        lag = {}
        if self.actuated:  # the shafts where the simulated joints are, and the tips' lag
            qpos, qvel, ctrl = self.servo(samples, q)
            q = qpos[np.asarray(self.qpos_adr)].astype(pos.dtype)
            err = norm(jax.vmap(rcm_fk)(jnp.asarray(self.ports, pos.dtype), q) - pos).astype(dtype)
            n = samples["_samples"] + 1
            mean = samples["tip_lag_mean_m"]
            lag = {"tip_lag_max_m": jnp.maximum(samples["tip_lag_max_m"], jnp.max(err)),
                   "tip_lag_mean_m": mean + (jnp.mean(err) - mean) / n.astype(dtype),
                   "_qpos": qpos, "_qvel": qvel, "_ctrl": ctrl, "_samples": n}
        shaft, env = self._collide(q)
        touching, env_touching = shaft < 0, env < 0
        return {
            "shaft_collisions": samples["shaft_collisions"] + (touching & ~samples["_in_shaft"]),
            "shaft_env_collisions": samples["shaft_env_collisions"] + jnp.sum(env_touching & ~samples["_in_env"], dtype=jnp.int32),
            "min_shaft_separation_m": jnp.minimum(samples["min_shaft_separation_m"], shaft.astype(dtype)),
            "unreachable_samples": samples["unreachable_samples"] + ~jnp.all(ok),
            "_in_shaft": touching,
            "_in_env": env_touching,
            "_next": (t + self.sample_every).astype(jnp.int32),
            **lag,
        }

    # ---- building one ----------------------------------------------------------------

    @staticmethod
    def load(file: Optional[str | Path] = None, ports: Optional[Sequence[Sequence[float]]] = None,
             prediction: str = "point", sample_every: int = DEFAULT_SAMPLE_EVERY, actuated: bool = False,
             substeps: Optional[int] = None, tick: float = Params().tau) -> "MjxArms":
        """The arm model of an MJCF file (default: the shipped `assets/psm_pair.xml`).

        The file names each arm's joints psm1_yaw, psm1_pitch, psm1_insertion (psm2_*: arm 2),
        its shaft geom psm1_shaft / psm2_shaft and its RCM body psm1_port / psm2_port; every
        other geom that collides with a shaft is environment. ports: (2, 3) RCM positions
        that replace the port bodies' (None: the file's). actuated: the joints are the
        file's position servos (one `<position>` actuator on each, gear 1, no timeconst),
        stepped by `mjx.step` `substeps` times a sample (None: `sample_every`, one step a
        tick) with the timestep sample_every · tick / substeps, `tick` the simulator's τ, s
        (the file's own timestep is not used). Raises ValueError naming what is missing or
        wrong, also where that timestep is too long for the servos (their linearised step
        diverges at the file's reference pose)."""
        import mujoco
        from mujoco import mjx

        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction = {prediction!r}: must be one of {', '.join(PREDICTIONS)}")
        if isinstance(sample_every, bool) or not isinstance(sample_every, int) or sample_every < 1:
            raise ValueError(f"sample_every = {sample_every!r}: must be an integer >= 1 (ticks)")
        if not isinstance(actuated, bool):
            raise ValueError(f"actuated = {actuated!r}: must be true or false")
        if substeps is not None and not actuated:
            raise ValueError(f"substeps = {substeps!r}: needs actuated = true (only servos are stepped)")
        if actuated:
            substeps = sample_every if substeps is None else substeps
            if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
                raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1 (mjx.step calls a sample)")
        else:
            substeps = 0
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
        mx_step, d_step, ctrl_adr = None, None, ()
        if actuated:  # checked before the kinematic model's slower set-up
            ctrl_adr = tuple(tuple(_servo(m, named("joint", f"psm{a}_{j}").id, f"psm{a}_{j}", path) for j in JOINTS)
                             for a in (1, 2))
            mx_step = mjx.put_model(_stepping_model(m, sample_every * tick / substeps, substeps, path))
            d_step = mjx.make_data(mx_step)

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
                       sample_every=sample_every, qpos_adr=tuple(adr), shaft_contacts=shaft_c, env_contacts=env_c,
                       mx_step=mx_step, d_step=d_step, substeps=substeps, ctrl_adr=ctrl_adr)


def _servo(m, joint: int, name: str, path: Path) -> int:
    """The index of the position actuator on `joint` of MjModel m (ValueError unless exactly one)."""
    import mujoco

    found = [i for i in range(m.nu)
             if m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[i, 0] == joint
             and m.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_NONE and m.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_FIXED
             and m.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE and m.actuator_gainprm[i, 0] > 0
             and m.actuator_biasprm[i, 1] == -m.actuator_gainprm[i, 0] and m.actuator_gear[i, 0] == 1]
    if len(found) != 1:
        raise ValueError(f"actuated = true: file = {str(path)!r} has {len(found)} position actuators on joint {name!r} "
                         "(needs one <position>, gear 1, no timeconst; docs/arms.md)")
    return found[0]


def _stepping_model(m, timestep: float, substeps: int, path: Path):
    """A copy of MjModel m for `mjx.step`: the timestep given, no contacts and no constraints
    (joint limits included: the servos follow the IK's values wherever they are, and the shafts
    pass through each other and the table as the kinematic model's do, so that collisions are
    counted, not resolved). ValueError naming `substeps` where its linearised step diverges
    (spectral radius > 1 at the reference pose qpos0, each servo at rest on its target)."""
    import copy

    import mujoco

    ms = copy.deepcopy(m)
    ms.opt.timestep = timestep
    ms.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d = mujoco.MjData(ms)
    mujoco.mj_forward(ms, d)
    d.ctrl[:] = d.actuator_length  # each servo at rest on its target
    a = np.zeros((2 * ms.nv + ms.na,) * 2)
    mujoco.mjd_transitionFD(ms, d, 1e-6, True, a, None, None, None)
    radius = float(np.max(np.abs(np.linalg.eigvals(a))))
    if radius > 1 + 1e-6:
        raise ValueError(f"substeps = {substeps}: the servos of {str(path)!r} diverge at mjx.step's timestep "
                         f"{timestep * 1e3:.3g} ms (spectral radius {radius:.4g}); raise substeps or soften the gains")
    return ms
