"""The simulator as the model: MuJoCo's own physics, rolled forward in batches.

A contact-rich simulator can be asked "what happens if I do this?" but not
differentiated, which is all a sampling planner needs. :class:`MujocoSimulator`
rolls N action sequences forward from the real env's full physics state with
``mujoco.rollout`` (C++, a thread pool with one ``MjData`` per thread), holding each
action for the env's frame skip, and hands the states at env-step boundaries to the
task's cost. The real env is never stepped for planning.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from torch import Tensor

from mbplan.models.base import SequenceModel

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


#: How many states' solver warm starts :meth:`MujocoSimulator.get_state` keeps (a batch's envs).
WARM_STATES = 256


class MujocoSimulator(SequenceModel):
    """Batched open-loop rollouts of a MuJoCo model, behind the planners' interface.

    States are MuJoCo's ``mjSTATE_FULLPHYSICS`` vectors ``(time, qpos, qvel, act, ...)``
    of size ``nstate``. Costs see float64 states on the planner's device.

    Args:
        source: a Gymnasium MuJoCo env (wrapped or not), or an ``MjModel``.
        frame_skip: physics steps per env step; taken from the env, 1 for a bare model.
        nthread: rollout threads (default: as many as ``torch`` uses); 1 (or 0) runs
            on the calling thread, which is faster than a pool of one.
        chunk_size: rollouts per thread-pool task (MuJoCo's default when None).

    Raises:
        TypeError: for a source that is neither a MuJoCo env nor an ``MjModel``.
        ValueError: for a frame skip below 1.
    """

    def __init__(
        self,
        source: Any,
        *,
        frame_skip: int | None = None,
        nthread: int | None = None,
        chunk_size: int | None = None,
    ) -> None:
        if isinstance(source, mujoco.MjModel):
            model, skip = source, 1
        else:
            env = getattr(source, "unwrapped", source)
            if not isinstance(getattr(env, "model", None), mujoco.MjModel):
                raise TypeError(f"expected a Gymnasium MuJoCo env or an MjModel, got {type(source).__name__}")
            model, skip = env.model, int(getattr(env, "frame_skip", 1))
        self.model: mujoco.MjModel = model
        self.frame_skip = int(frame_skip if frame_skip is not None else skip)
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip must be at least 1, got {self.frame_skip}")
        self.nthread = int(torch.get_num_threads() if nthread is None else nthread)
        if self.nthread < 0:
            raise ValueError(f"nthread must be >= 0, got {self.nthread}")
        self.chunk_size = chunk_size
        self.nstate = int(mujoco.mj_stateSize(model, FULLPHYSICS))
        self.nu = int(model.nu)
        pool_threads = self.nthread if self.nthread > 1 else 0
        self._pool: mj_rollout.Rollout | None = mj_rollout.Rollout(nthread=pool_threads)
        self._datas = [mujoco.MjData(model) for _ in range(max(pool_threads, 1))]
        self._out: np.ndarray | None = None
        # the qacc_warmstart of each state get_state read lately, by the state's bytes
        self._warm: dict[bytes, np.ndarray] = {}
        self.physics_steps = 0  # counted for throughput reports

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.model.opt.timestep) * self.frame_skip

    def get_state(self, env: Any) -> np.ndarray:
        """``(nstate,)`` float64 full physics state of a MuJoCo env's data.

        The env's constraint-solver warm start (``qacc_warmstart``, not part of
        ``mjSTATE_FULLPHYSICS``) is remembered with it: rollouts that start from exactly
        this state start the solver from it too, so they repeat the env's own next steps
        bit for bit instead of differing by ~1e-9 once contacts are active.
        """
        data = getattr(env, "unwrapped", env).data
        state = np.empty(self.nstate, dtype=np.float64)
        mujoco.mj_getState(self.model, data, state, FULLPHYSICS)
        key = state.tobytes()
        self._warm.pop(key, None)  # read again: the newest
        if len(self._warm) >= WARM_STATES:  # the oldest first: a batch's envs are read in turn
            del self._warm[next(iter(self._warm))]
        self._warm[key] = np.array(data.qacc_warmstart, dtype=np.float64)
        return state

    def get_states(self, envs: Any) -> np.ndarray:
        """``(B, nstate)``: :meth:`get_state` of each of ``envs`` (a sync vector env's
        ``envs``, whose states a batch plans from), each one's warm start remembered."""
        return np.stack([self.get_state(env) for env in envs])

    def set_state(self, env: Any, state: Any) -> None:
        """Put a MuJoCo env's data into ``state (nstate,)`` and recompute derived quantities."""
        data = getattr(env, "unwrapped", env).data
        s = self._check_states(state).reshape(-1)
        mujoco.mj_setState(self.model, data, s, FULLPHYSICS)
        mujoco.mj_forward(self.model, data)

    def _check_states(self, state: Any) -> np.ndarray:
        s = state.detach().cpu().numpy() if isinstance(state, Tensor) else np.asarray(state)
        s = np.ascontiguousarray(s, dtype=np.float64)
        if s.shape[-1] != self.nstate or s.ndim not in (1, 2):
            raise ValueError(
                f"state must have shape (nstate={self.nstate},) or (B, {self.nstate}), got {s.shape}"
            )
        if not np.isfinite(s).all():
            raise ValueError("state holds NaN or inf")
        return s

    def rollout_numpy(self, state: Any, actions: Any) -> np.ndarray:
        """States after each env step of open-loop action sequences.

        Args:
            state: ``(nstate,)`` shared start state, or ``(N, nstate)`` one per sequence.
            actions: ``(N, H, nu)`` actions, each held for ``frame_skip`` physics steps.

        Returns:
            ``(N, H, nstate)`` float64 states at the env-step boundaries. The array is
            reused by the next call; copy it to keep it.
        """
        s = self._check_states(state)
        u = actions.detach().cpu().numpy() if isinstance(actions, Tensor) else np.asarray(actions)
        if u.ndim != 3 or u.shape[-1] != self.nu:
            raise ValueError(f"actions must have shape (N, H, nu={self.nu}), got {u.shape}")
        n, h, _ = u.shape
        if s.ndim == 2 and s.shape[0] not in (1, n):
            raise ValueError(f"{s.shape[0]} start states for {n} action sequences")
        fs = self.frame_skip
        ctrl = np.repeat(np.asarray(u, dtype=np.float64), fs, axis=1) if fs > 1 else u.astype(np.float64)
        ctrl = np.ascontiguousarray(ctrl)
        s0 = np.ascontiguousarray(np.broadcast_to(s.reshape(-1, self.nstate), (n, self.nstate)))
        kwargs: dict[str, Any] = {}
        warm = self._warm.get(s.tobytes()) if s.ndim == 1 else None
        if warm is not None:
            kwargs["initial_warmstart"] = np.ascontiguousarray(np.broadcast_to(warm, (n, self.model.nv)))
        return self._rollout(s0, ctrl, (n, h), kwargs)

    def _rollout(
        self, s0: np.ndarray, ctrl: np.ndarray, nh: tuple[int, int], kwargs: dict[str, Any]
    ) -> np.ndarray:
        n, h = nh
        fs = self.frame_skip
        shape = (n, h * fs, self.nstate)
        if self._out is None or self._out.shape != shape:
            self._out = np.empty(shape, dtype=np.float64)
        if self.chunk_size is not None:
            kwargs["chunk_size"] = int(self.chunk_size)
        if self._pool is None:
            raise RuntimeError("the simulator was closed")
        self._pool.rollout(self.model, self._datas, s0, ctrl, state=self._out, **kwargs)
        self.physics_steps += n * h * fs
        return self._out[:, fs - 1 :: fs]

    def rollout_batch(self, states: Any, actions: Any) -> np.ndarray:
        """States after each env step of ``N`` sequences from each of ``B`` start states, in
        one ``mujoco.rollout`` call of all ``B x N``.

        Args:
            states: ``(B, nstate)`` start states; each one :meth:`get_state` read lately
                starts the constraint solver from that env's warm start, as an unbatched
                rollout from it does, so the rollouts are the unbatched ones bit for bit.
            actions: ``(B, N, H, nu)`` actions, state ``b``'s sequences in row ``b``.

        Returns:
            ``(B, N, H, nstate)`` float64 states (reused by the next call; copy to keep).
        """
        s = self._check_states(states)
        u = actions.detach().cpu().numpy() if isinstance(actions, Tensor) else np.asarray(actions)
        if s.ndim != 2 or u.ndim != 4 or u.shape[0] != s.shape[0] or u.shape[-1] != self.nu:
            raise ValueError(
                f"states (B, nstate={self.nstate}) and actions (B, N, H, nu={self.nu}) expected, "
                f"got {s.shape} and {u.shape}"
            )
        b, n, h, _ = u.shape
        fs = self.frame_skip
        flat = u.reshape(b * n, h, self.nu).astype(np.float64)
        ctrl = np.ascontiguousarray(np.repeat(flat, fs, axis=1) if fs > 1 else flat)
        s0 = np.ascontiguousarray(np.repeat(s, n, axis=0))
        kwargs: dict[str, Any] = {}
        warms = [self._warm.get(row.tobytes()) for row in s]
        if all(w is not None for w in warms):
            kwargs["initial_warmstart"] = np.ascontiguousarray(np.repeat(np.stack(warms), n, axis=0))  # type: ignore[arg-type]
        return self._rollout(s0, ctrl, (b * n, h), kwargs).reshape(b, n, h, self.nstate)

    def rollout_sequences(self, state: Tensor, actions: Tensor) -> Tensor:
        """As :meth:`rollout_numpy`, for the planners: ``(N, H, nstate)`` float64 on the actions' device."""
        states = self.rollout_numpy(state, actions)
        return torch.from_numpy(np.ascontiguousarray(states)).to(actions.device)

    def __call__(self, state: Tensor, action: Tensor) -> Tensor:
        """One env step of a batch: ``(B, nstate), (B, nu) -> (B, nstate)``.

        The :data:`~mbplan.types.Dynamics` form, for code that steps models one step
        at a time; planning goes through :meth:`rollout_sequences`, which is faster.
        """
        nxt = self.rollout_numpy(state, action.unsqueeze(1))[:, 0]
        return torch.from_numpy(np.ascontiguousarray(nxt)).to(device=action.device, dtype=state.dtype)

    def close(self) -> None:
        """Shut the rollout thread pool down."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
