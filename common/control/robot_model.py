"""Rigid-body model of an arm (pinocchio) and its once-per-tick kinematic snapshot.

:class:`RobotModel` is the controller's *estimated* model (the hatted quantities of
thesis (3.2): B̂(q), n̂(q, q̇)); the simulated plant keeps its own true parameters, so
:meth:`RobotModel.perturbed` builds such an estimate from a nominal model.

:meth:`RobotModel.compute` returns a read-only :class:`Kinematics` snapshot (pink's
``Configuration`` idea): everything a control tick needs (joint inertia, bias
torques, gravity, frame poses, Jacobians, J̇q̇) is computed once and every term of
the controller reads the same snapshot.

Conventions:
    * Frame quantities are expressed in ``LOCAL_WORLD_ALIGNED``: origin at the frame,
      axes of the world. Twists and Jacobian rows are ordered linear first
      (rows 0..2, [m/s]), then angular (rows 3..5, [rad/s]).
    * ``h = n(q, v) = C(q, v) v + g(q)`` [N m] (bias torques), so that the dynamics
      read ``M(q) q̈ + h = tau``.
"""

from __future__ import annotations

import math
import os
import sys
import sysconfig
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin
from teleop.common.errors import ModelError

__all__ = ["Kinematics", "RobotModel", "panda_urdf_path"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_add_reduce = np.add.reduce

_PANDA_RELATIVE = Path("share/example-robot-data/robots/panda_description/urdf/panda.urdf")


def panda_urdf_path() -> Path:
    """Locate the Franka Panda URDF shipped by the ``example-robot-data`` wheel.

    The cmeel wheel of example-robot-data 6 installs data only (no python module), under
    ``<site-packages>/cmeel.prefix``. Meshes are not needed: the model is built with
    :func:`pinocchio.buildModelFromUrdf` (kinematics and inertias only).

    Returns:
        Path of ``panda.urdf``.

    Raises:
        ModelError: example-robot-data is not installed in this environment.
    """
    roots = [Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix", Path(sys.prefix)]
    roots += [Path(p) / "cmeel.prefix" for p in sys.path if p]
    env = os.environ.get("ROS_PACKAGE_PATH", "")
    roots += [Path(p).parent.parent for p in env.split(os.pathsep) if p]
    for root in roots:
        candidate = root / _PANDA_RELATIVE
        if candidate.is_file():
            return candidate
    raise ModelError(
        f"panda.urdf not found under {_PANDA_RELATIVE} in any of "
        f"{sorted({str(r) for r in roots})[:5]}...; is example-robot-data installed?"
    )


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class Kinematics:
    """Read-only snapshot of the robot state at one control tick.

    Built by :meth:`RobotModel.compute` (through :func:`_snapshot`, which fills the slots
    directly); do not construct it. Arrays are
    read-only views owned by the snapshot; a later ``compute()`` never changes them.

    Attributes:
        q: joint positions, shape (nq,) [rad or m].
        v: joint velocities, shape (nv,) [rad/s or m/s].
        M: joint-space inertia B(q), symmetric positive definite, shape (nv, nv).
        h: bias torques n(q, v) = C(q, v) v + g(q), shape (nv,) [N m].
        g: gravity torques g(q), shape (nv,) [N m].
        ee_frame: name of the default frame of the frame queries.
    """

    __slots__ = ("M", "_frames", "_robot", "_stamp", "ee_frame", "g", "h", "q", "v")

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"Kinematics is read-only (tried to set {name!r})")

    def __repr__(self) -> str:
        return (
            f"Kinematics(robot={self._robot.name!r}, ee_frame={self.ee_frame!r}, "
            f"q={np.array2string(self.q, precision=4)})"
        )

    def _frame(self, frame: str | None) -> tuple[np.ndarray, ...]:
        name = self.ee_frame if frame is None else frame
        cached = self._frames.get(name)
        if cached is None:
            cached = self._robot._frame_terms(name, self.q, self.v, self._stamp)
            self._frames[name] = cached
        return cached

    @property
    def frames(self) -> tuple[str, ...]:
        """Names of the frames computed so far (ee frame and extra frames first)."""
        return tuple(self._frames)

    def pose(self, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a frame.

        Args:
            frame: frame name; ``None`` is the end-effector frame.

        Returns:
            ``(R, p)``: rotation, shape (3, 3), and position, shape (3,) [m], of the
            frame in the world.
        """
        terms = self._frame(frame)
        return terms[0], terms[1]

    def jacobian(self, frame: str | None = None) -> np.ndarray:
        """Frame Jacobian J(q) in LOCAL_WORLD_ALIGNED, linear rows first.

        Args:
            frame: frame name; ``None`` is the end-effector frame.

        Returns:
            J, shape (6, nv), such that ``J @ v`` is ``(ṗ [m/s], ω [rad/s])``.
        """
        return self._frame(frame)[2]

    def jdot_qdot(self, frame: str | None = None) -> np.ndarray:
        """Drift acceleration J̇(q, v) v of a frame (thesis (2.8), (3.9)).

        The classical acceleration (p̈, ω̇) of the frame at zero joint acceleration,
        in LOCAL_WORLD_ALIGNED, so that ``ẍ = J q̈ + J̇ q̇`` with the same J as
        :meth:`jacobian`.

        Args:
            frame: frame name; ``None`` is the end-effector frame.

        Returns:
            Shape (6,): [m/s²] then [rad/s²].
        """
        return self._frame(frame)[3]

    def velocity(self, frame: str | None = None) -> np.ndarray:
        """Frame twist ``J v``, linear [m/s] then angular [rad/s], shape (6,)."""
        return self._frame(frame)[4]


_new = object.__new__
_set_robot, _set_stamp, _set_frames, _set_q, _set_v, _set_M, _set_h, _set_g, _set_ee = (
    getattr(Kinematics, _n).__set__ for _n in ("_robot", "_stamp", "_frames", "q", "v", "M", "h", "g", "ee_frame")
)


def _snapshot(
    robot: RobotModel,
    stamp: int,
    q: np.ndarray,
    v: np.ndarray,
    M: np.ndarray,
    h: np.ndarray,
    g: np.ndarray,
    frames: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
) -> Kinematics:
    """``Kinematics(robot, stamp, q, v, M, h, g, frames)`` of :meth:`RobotModel.compute`,
    through the slot descriptors (no Python-level ``__init__`` and helper calls)."""
    k = _new(Kinematics)
    q.flags.writeable = v.flags.writeable = M.flags.writeable = h.flags.writeable = g.flags.writeable = False
    _set_robot(k, robot)
    _set_stamp(k, stamp)
    _set_frames(k, frames)
    _set_q(k, q)
    _set_v(k, v)
    _set_M(k, M)
    _set_h(k, h)
    _set_g(k, g)
    _set_ee(k, robot.ee_frame)
    return k


class RobotModel:
    """Rigid-body model (pinocchio) of an arm; the controller's *estimated* model.

    Attributes:
        name: model name (from the URDF or the pinocchio model).
        nq: number of configuration coordinates.
        nv: number of joint velocities.
        ee_frame: end-effector frame, default of every frame query.
        extra_frames: frames precomputed by :meth:`compute` besides the ee frame.
        lower: joint position lower limits, shape (nq,) [rad or m] (may be -inf).
        upper: joint position upper limits, shape (nq,) [rad or m] (may be +inf).
        effort: joint torque limits, shape (nv,) [N m] (``inf`` where unknown).
        velocity_limit: joint velocity limits, shape (nv,) [rad/s] (``inf`` where unknown).
    """

    def __init__(self, model: pin.Model, ee_frame: str, *, extra_frames: Sequence[str] = ()) -> None:
        """Wrap a pinocchio model (copied); prefer :meth:`from_urdf` / :meth:`from_pinocchio`.

        Raises:
            ModelError: unknown frame, non-finite or invalid inertia.
        """
        model = pin.Model(model)
        frames = [ee_frame, *[f for f in extra_frames if f != ee_frame]]
        for f in frames:
            if not model.existFrame(f):
                known = [fr.name for fr in model.frames]
                raise ModelError(f"frame {f!r} not in model {model.name!r}; frames: {known}")
        _check_inertias(model)
        self._model = model
        self._data = model.createData()
        self._scratch = model.createData()
        self._kin_data = model.createData()  # frame_pose_jacobian's
        self._stamp = 0
        self.name: str = model.name
        self.ee_frame: str = ee_frame
        self.extra_frames: tuple[str, ...] = tuple(frames[1:])
        self._frame_ids = {f: model.getFrameId(f) for f in frames}
        self._frame_items = tuple(self._frame_ids.items())
        self._kin_fids: dict[str, int] = {}
        self._lower = np.tril(np.ones((model.nv, model.nv), dtype=bool), -1)
        self.nq: int = model.nq
        self.nv: int = model.nv
        self.lower: np.ndarray = _readonly(np.array(model.lowerPositionLimit, dtype=float))
        self.upper: np.ndarray = _readonly(np.array(model.upperPositionLimit, dtype=float))
        effort = np.array(model.effortLimit, dtype=float)
        effort[~(effort > 0)] = np.inf  # URDF without <limit effort>: unknown, not zero
        self.effort: np.ndarray = _readonly(effort)
        vel = np.array(model.velocityLimit, dtype=float)
        vel[~(vel > 0)] = np.inf
        self.velocity_limit: np.ndarray = _readonly(vel)

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_urdf(
        cls,
        path: str | os.PathLike[str],
        ee_frame: str,
        *,
        extra_frames: Sequence[str] = (),
        locked_joints: Sequence[str] = (),
    ) -> RobotModel:
        """Build from a URDF (kinematics and inertias only; meshes are not loaded).

        Args:
            path: URDF file.
            ee_frame: end-effector frame name (a link or joint frame of the URDF).
            extra_frames: further frames precomputed at every :meth:`compute`.
            locked_joints: joints to remove (e.g. gripper fingers), locked at the
                middle of their limits (0 where a limit is infinite).

        Raises:
            ModelError: the file is missing or unreadable, or a name is unknown.
        """
        p = Path(path)
        if not p.is_file():
            raise ModelError(f"URDF not found: {p}")
        try:
            model = pin.buildModelFromUrdf(str(p))
        except (RuntimeError, ValueError) as exc:
            raise ModelError(f"cannot parse URDF {p}: {exc}") from exc
        if locked_joints:
            model = _lock(model, locked_joints)
        return cls(model, ee_frame, extra_frames=extra_frames)

    @classmethod
    def from_pinocchio(
        cls, model: pin.Model, ee_frame: str, *, extra_frames: Sequence[str] = ()
    ) -> RobotModel:
        """Wrap an existing pinocchio model (copied, so later edits to it do not leak).

        Gravity is the model's own ``model.gravity``.
        """
        return cls(model, ee_frame, extra_frames=extra_frames)

    @classmethod
    def panda(cls, *, extra_frames: Sequence[str] = (), ee_frame: str = "panda_hand_tcp") -> RobotModel:
        """Franka Panda arm (7 DoF, fingers locked) from example-robot-data."""
        return cls.from_urdf(
            panda_urdf_path(),
            ee_frame,
            extra_frames=extra_frames,
            locked_joints=("panda_finger_joint1", "panda_finger_joint2"),
        )

    # --------------------------------------------------------------- parameters
    @property
    def pin_model(self) -> pin.Model:
        """A copy of the underlying pinocchio model."""
        return pin.Model(self._model)

    @property
    def n_bodies(self) -> int:
        """Number of moving bodies (one per joint; fixed links are merged into them)."""
        return self._model.njoints - 1

    @property
    def masses(self) -> np.ndarray:
        """Body masses, shape (n_bodies,) [kg], in pinocchio joint order."""
        return np.array([I.mass for I in self._model.inertias[1:]])

    @property
    def coms(self) -> np.ndarray:
        """Body centres of mass in their joint frames, shape (n_bodies, 3) [m]."""
        return np.array([np.array(I.lever) for I in self._model.inertias[1:]])

    @property
    def rotational_inertias(self) -> np.ndarray:
        """Body inertia tensors about the CoM, shape (n_bodies, 3, 3) [kg m²]."""
        return np.array([np.array(I.inertia) for I in self._model.inertias[1:]])

    def scaled(
        self,
        mass: Sequence[float] | float | None = None,
        com: Sequence[float] | float | None = None,
        inertia: Sequence[float] | float | None = None,
    ) -> RobotModel:
        """Copy with body inertial parameters scaled; kinematics unchanged.

        Each argument is one factor per body (shape (n_bodies,), pinocchio joint
        order) or a scalar for all; ``None`` keeps the value. The CoM lever is scaled
        as a vector; the rotational inertia about the CoM is scaled as a whole, so it
        stays symmetric positive (semi)definite and keeps the triangle inequality.

        Raises:
            ModelError: a factor is non-finite or not positive, or has the wrong length.
        """
        nb = self.n_bodies
        fm, fc, fi = (_factors(a, nb, n) for a, n in ((mass, "mass"), (com, "com"), (inertia, "inertia")))
        model = pin.Model(self._model)
        for k in range(nb):
            old = model.inertias[k + 1]
            model.inertias[k + 1] = pin.Inertia(
                old.mass * fm[k], np.array(old.lever) * fc[k], np.array(old.inertia) * fi[k]
            )
        return RobotModel(model, self.ee_frame, extra_frames=self.extra_frames)

    def perturbed(self, rel_error: float, seed: int) -> RobotModel:
        """Copy with every body's mass, CoM offset and inertia off by a random factor.

        Each of the three parameters of each body is multiplied by its own factor drawn
        uniformly in ``[1 - rel_error, 1 + rel_error]`` (thesis Sec. 3.7 uses 20 %);
        the kinematics (and joint limits) are the same. Deterministic for a seed.

        Args:
            rel_error: relative error, in [0, 1).
            seed: seed of the ``numpy.random.default_rng`` drawing the factors.

        Raises:
            ModelError: rel_error outside [0, 1).
        """
        if not (np.isfinite(rel_error) and 0.0 <= rel_error < 1.0):
            raise ModelError(f"rel_error must be in [0, 1), got {rel_error!r}")
        rng = np.random.default_rng(seed)
        f = rng.uniform(1.0 - rel_error, 1.0 + rel_error, size=(3, self.n_bodies))
        return self.scaled(mass=f[0], com=f[1], inertia=f[2])

    # ----------------------------------------------------------------- compute
    def compute(self, q: np.ndarray, v: np.ndarray) -> Kinematics:
        """Compute everything a control tick needs, once.

        Runs ``computeAllTerms`` once (M, h, g, joint Jacobians, and the joint
        velocities and zero-acceleration joint accelerations that J̇q̇ is read from),
        then fills the ee frame and the extra frames. Other frames are computed lazily
        on first request.

        Args:
            q: joint positions, shape (nq,).
            v: joint velocities, shape (nv,).

        Raises:
            ModelError: wrong shape or non-finite value.
        """
        q = _vector(q, self.nq, "q")
        v = _vector(v, self.nv, "v")
        # computeAllTerms also fills data.g (generalized gravity) and data.a (the
        # spatial accelerations at zero joint acceleration, i.e. the J̇q̇ pass)
        pin.computeAllTerms(self._model, self._data, q, v)
        self._stamp += 1
        return self._snapshot_of_data(q, v)

    def _snapshot_of_data(self, q: np.ndarray, v: np.ndarray) -> Kinematics:
        """The :class:`Kinematics` of what ``computeAllTerms`` left in ``self._data`` for
        the validated ``q``, ``v`` (owned by the snapshot)."""
        data = self._data
        M = np.array(data.M, order="C")  # data.M is a view into pinocchio's memory: copy
        np.copyto(M, M.T, where=self._lower)  # symmetric from the upper triangle
        frames = {f: self._read_frame(data, fid, v) for f, fid in self._frame_items}
        return _snapshot(self, self._stamp, q, v, M, np.array(data.nle), np.array(data.g), frames)

    def compute_views(
        self, q: np.ndarray, v: np.ndarray, frame_ids: tuple[int, ...]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[tuple[np.ndarray, ...]]]:
        """The terms of :meth:`compute` as views into pinocchio's data, for one compiled
        call that reads them at once (the MPSMC's native tick): no snapshot, no copies.

        Runs the same ``computeAllTerms`` as :meth:`compute`, so that :meth:`snapshot`
        right after gives the :class:`Kinematics` :meth:`compute` would have (the same
        bits). The views are valid until the next computation on this model.

        Args:
            q: joint positions, shape (nq,).
            v: joint velocities, shape (nv,).
            frame_ids: the frames to read, as :meth:`frame_id` gives them.

        Returns:
            ``(q, v, M, h, frames)``: the validated copies of q and v, B(q) as pinocchio
            holds it (column-major, only its upper triangle filled), n(q, v), and per
            frame ``(R, p, J, J̇q̇, J v)`` as in the snapshot's frames.

        Raises:
            ModelError: wrong shape or non-finite value.
        """
        q = _vector(q, self.nq, "q")
        v = _vector(v, self.nv, "v")
        model, data = self._model, self._data
        pin.computeAllTerms(model, data, q, v)
        self._stamp += 1
        frames = []
        for fid in frame_ids:
            oMf = pin.updateFramePlacement(model, data, fid)
            J = pin.getFrameJacobian(model, data, fid, _LWA)
            frames.append((oMf.rotation, oMf.translation, J,
                           pin.getFrameClassicalAcceleration(model, data, fid, _LWA).vector, J @ v))
        return q, v, data.M, data.nle, frames

    def snapshot(self, q: np.ndarray, v: np.ndarray) -> Kinematics:
        """The :class:`Kinematics` of the latest :meth:`compute_views` (whose validated
        ``q``, ``v`` are passed back): what :meth:`compute` would have returned."""
        return self._snapshot_of_data(q, v)

    def frame_id(self, frame: str | None) -> int:
        """Pinocchio's id of a frame (``None``: the ee frame).

        Raises:
            ModelError: a frame not in the model.
        """
        name = self.ee_frame if frame is None else frame
        if not self._model.existFrame(name):
            known = [fr.name for fr in self._model.frames]
            raise ModelError(f"frame {name!r} not in model {self.name!r}; frames: {known}")
        return int(self._model.getFrameId(name))

    def _read_frame(
        self, data: pin.Data, fid: int, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        oMf = pin.updateFramePlacement(self._model, data, fid)  # returns data.oMf[fid]
        J = pin.getFrameJacobian(self._model, data, fid, _LWA)  # a fresh array: no copy
        a = pin.getFrameClassicalAcceleration(self._model, data, fid, _LWA)
        R = np.array(oMf.rotation)  # views into pinocchio's memory: copied
        p = np.array(oMf.translation)
        av = np.array(a.vector)
        Jv = J @ v
        R.flags.writeable = p.flags.writeable = J.flags.writeable = False
        av.flags.writeable = Jv.flags.writeable = False
        return R, p, J, av, Jv

    def _frame_terms(
        self, frame: str, q: np.ndarray, v: np.ndarray, stamp: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Terms of a frame not precomputed, for the snapshot (q, v, stamp)."""
        if not self._model.existFrame(frame):
            known = [fr.name for fr in self._model.frames]
            raise ModelError(f"frame {frame!r} not in model {self.name!r}; frames: {known}")
        fid = self._model.getFrameId(frame)
        if stamp == self._stamp:
            data = self._data  # still holds this snapshot's kinematics
        else:
            data = self._scratch
            pin.computeJointJacobians(self._model, data, q)
            pin.forwardKinematics(self._model, data, q, v, np.zeros(self.nv))
        return self._read_frame(data, fid, v)

    def frame_pose_jacobian(self, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Kinematics alone, for a position-controlled arm: the frame's rotation (3, 3),
        position (3,) and LOCAL_WORLD_ALIGNED Jacobian (6, nv) at ``q``, as
        :meth:`compute` gives them (the same bits: pinocchio's ``computeJointJacobians``
        runs the forward pass that ``computeAllTerms`` runs) without the dynamics terms
        (M, h, g, J̇q̇), about 7 us against 28 us on the Panda. Its own ``pin.Data``:
        :meth:`compute`'s snapshot is left as it was.

        Raises:
            ModelError: wrong shape, non-finite value, or a frame not in the model.
        """
        q = _vector(q, self.nq, "q")
        fid = self._kin_fids.get(frame)
        if fid is None:
            if not self._model.existFrame(frame):
                known = [fr.name for fr in self._model.frames]
                raise ModelError(f"frame {frame!r} not in model {self.name!r}; frames: {known}")
            fid = self._kin_fids[frame] = self._model.getFrameId(frame)
        model, data = self._model, self._kin_data
        pin.computeJointJacobians(model, data, q)
        oMf = pin.updateFramePlacement(model, data, fid)
        J = pin.getFrameJacobian(model, data, fid, _LWA)  # a fresh array
        return np.array(oMf.rotation), np.array(oMf.translation), J

    def forward_dynamics(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations q̈ = M⁻¹ (tau − h) by ABA, shape (nv,) [rad/s²].

        Uses scratch data: does not disturb the latest :class:`Kinematics`.
        """
        q = _vector(q, self.nq, "q")
        v = _vector(v, self.nv, "v")
        tau = _vector(tau, self.nv, "tau")
        return np.array(pin.aba(self._model, self._scratch, q, v, tau))

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Joint torques tau = M a + h by RNEA, shape (nv,) [N m]; uses scratch data."""
        q = _vector(q, self.nq, "q")
        v = _vector(v, self.nv, "v")
        a = _vector(a, self.nv, "a")
        return np.array(pin.rnea(self._model, self._scratch, q, v, a))

    def neutral(self) -> np.ndarray:
        """Neutral configuration, shape (nq,)."""
        return np.array(pin.neutral(self._model))

    def __repr__(self) -> str:
        return (
            f"RobotModel(name={self.name!r}, nq={self.nq}, nv={self.nv}, "
            f"ee_frame={self.ee_frame!r}, extra_frames={self.extra_frames!r}, "
            f"mass={self.masses.sum():.4g} kg)"
        )


# ---------------------------------------------------------------------- helpers
def _vector(x: np.ndarray, n: int, name: str) -> np.ndarray:
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):
        a = x.copy()  # the common case: one copy, no conversion
    else:
        a = np.array(x, dtype=float).reshape(-1) if np.ndim(x) <= 1 else None
        if a is None or a.shape != (n,):
            raise ModelError(f"{name} must have shape ({n},), got {np.shape(x)}")
    # a finite sum implies finite entries (inf and NaN propagate); only a sum that
    # is not finite (or overflows) needs the entry-wise check
    if not math.isfinite(_add_reduce(a)) and not np.all(np.isfinite(a)):
        raise ModelError(f"{name} has non-finite entries: {a}")
    return a


def _factors(f: Sequence[float] | float | None, nb: int, name: str) -> np.ndarray:
    if f is None:
        return np.ones(nb)
    a = np.broadcast_to(np.asarray(f, dtype=float), (nb,)) if np.ndim(f) == 0 else np.asarray(f, float)
    if a.shape != (nb,):
        raise ModelError(f"{name} factors must be a scalar or have shape ({nb},), got {a.shape}")
    if not np.all(np.isfinite(a) & (a > 0)):
        raise ModelError(f"{name} factors must be finite and positive, got {a}")
    return a


def _check_inertias(model: pin.Model) -> None:
    for k in range(1, model.njoints):
        I = model.inertias[k]
        In = np.array(I.inertia)
        if not (np.isfinite(I.mass) and I.mass >= 0 and np.all(np.isfinite(In)) and np.all(np.isfinite(I.lever))):
            raise ModelError(f"body of joint {model.names[k]!r}: non-finite or negative inertia {I}")
        if I.mass == 0 and not np.any(In):
            continue
        ev = np.linalg.eigvalsh(0.5 * (In + In.T))
        tol = 1e-12 * max(1.0, float(np.max(np.abs(ev))))
        if ev[0] < -tol or ev[0] + ev[1] < ev[2] - tol:
            raise ModelError(
                f"body of joint {model.names[k]!r}: inertia about CoM not physically valid "
                f"(eigenvalues {ev})"
            )


def _lock(model: pin.Model, names: Sequence[str]) -> pin.Model:
    ids = []
    for n in names:
        if not model.existJointName(n):
            raise ModelError(f"joint {n!r} to lock not in model {model.name!r}; joints: {list(model.names)}")
        ids.append(model.getJointId(n))
    lo, hi = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
    q_ref = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    q_ref = np.where(np.isfinite(q_ref), q_ref, np.array(pin.neutral(model)))
    return pin.buildReducedModel(model, ids, q_ref)
