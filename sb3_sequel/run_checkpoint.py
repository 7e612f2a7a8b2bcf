"""Crash-safe checkpoints of a run without a PreferenceCallback (e.g. the true-reward reference run).

A :class:`~sb3_sequel.PreferenceCallback` checkpoints its own run (agent, replay buffer, VecNormalize and every
piece of preference data, see :mod:`sb3_sequel.checkpoint`). :class:`RunCheckpoint` writes the agent's part of the
same checkpoint for any other SB3 run, in the same format (``RUN/checkpoint/``, generations named by a manifest with
checksums, the previous generation kept), so that ``sb3-sequel train --resume RUN`` continues it too.
``sb3-sequel train --method true`` adds one with ``save_path="auto"``; in plain SB3 code::

    agent.learn(1_000_000, callback=RunCheckpoint("runs/hopper", checkpoint_freq=20_000))
    # killed; later:
    agent = sb3_sequel.checkpoint.load_agent("runs/hopper", PPO, venv)
    agent.learn(1_000_000, callback=RunCheckpoint("runs/hopper", resume_from="runs/hopper"))

The resumed run's clock continues the killed one's: at the start of training the agent's ``num_timesteps`` is set
to the checkpoint's, so ``learn(total)`` runs the timesteps that were left (RL Zoo restarts the counter when it
continues an agent), learning-rate schedules continue where they were, and the next checkpoint comes
``checkpoint_freq`` timesteps after the restored one.
"""

from __future__ import annotations

import os

from stable_baselines3.common.callbacks import BaseCallback

from sb3_sequel.checkpoint import read_manifest, write_checkpoint
from sb3_sequel.rundir import monitor_dir

#: the default distance between two checkpoints, in timesteps (the PreferenceCallback's default ``feedback_freq``)
DEFAULT_CHECKPOINT_FREQ = 20_000


class RunCheckpoint(BaseCallback):
    """Write a checkpoint of the agent (with its replay buffer and VecNormalize statistics) every
    ``checkpoint_freq`` timesteps: at the start of the first rollout that many timesteps after the last checkpoint,
    so the agent saved has trained on every step before it (the one that collects the next rollout). The last
    rollout of a learn() is followed by no checkpoint: RL Zoo saves the final agent itself.

    :param save_path: the run directory; checkpoints go into ``save_path/checkpoint``. ``"auto"``: the folder of
        the first training env's Monitor file (RL Zoo's run directory), else the SB3 logger's folder; with
        ``resume_from``, that run's directory
    :param checkpoint_freq: timesteps between two checkpoints (a positive integer)
    :param resume_from: the run directory of a killed run whose agent this learn() continues: its checkpoint's
        timesteps become the agent's (see the module docstring)
    :param verbose: 1 prints a line per checkpoint
    """

    def __init__(
        self,
        save_path: str | os.PathLike = "auto",
        checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ,
        resume_from: str | os.PathLike | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if isinstance(checkpoint_freq, bool) or not isinstance(checkpoint_freq, int) or checkpoint_freq < 1:
            raise ValueError(f"checkpoint_freq must be a positive integer (timesteps), got {checkpoint_freq!r}")
        if not isinstance(save_path, (str, os.PathLike)):
            raise ValueError(f"save_path must be a folder or 'auto', got {save_path!r}")
        self.save_path_arg = os.fspath(save_path)
        self.checkpoint_freq = checkpoint_freq
        self.resume_from = None if resume_from is None else os.fspath(resume_from)
        self.save_path: str | None = None
        self.restored_timesteps: int | None = None
        self._checkpointed_at = 0
        self._wrote = False  # a learn() called again with this callback continues its own checkpoints

    @property
    def folder(self) -> str:
        """``save_path/checkpoint`` (known once training started)."""
        if self.save_path is None:
            raise RuntimeError("RunCheckpoint's folder is known once training has started")
        return os.path.join(self.save_path, "checkpoint")

    def _resolve_save_path(self) -> str:
        if self.save_path_arg != "auto":
            return self.save_path_arg
        if self.resume_from is not None:
            return self.resume_from
        folder = monitor_dir(self.training_env) or (self.logger.get_dir() if self.logger is not None else None)
        if not folder:
            raise ValueError(
                "RunCheckpoint(save_path='auto') found no run directory (no Monitor file in this process and no "
                "SB3 logger folder): give save_path a folder"
            )
        return folder

    def _on_training_start(self) -> None:
        self.save_path = self._resolve_save_path()
        self._checkpointed_at = int(self.model.num_timesteps)
        if self.resume_from is None and not self._wrote:
            there = read_manifest(self.folder, missing_ok=True, verify=False)
            if there is not None:  # its next generations would rotate that run's checkpoint away
                raise ValueError(
                    f"save_path {self.save_path!r} already holds the checkpoint of a run (at "
                    f"{int(there.get('num_timesteps', 0))} timesteps): continue it with resume_from={self.save_path!r} "
                    "(and its agent), or choose another save_path"
                )
        if self.resume_from is None or self.restored_timesteps is not None:
            return
        manifest = read_manifest(os.path.join(self.resume_from, "checkpoint"))  # the generation the agent came from
        assert manifest is not None
        if manifest.get("fallback"):
            print(f"sb3-sequel: {manifest['fallback']}")
        done = int(manifest.get("num_timesteps", 0))
        if self.model.num_timesteps < done:  # RL Zoo restarts the counter when it continues an agent
            self.model.num_timesteps = done
        self._checkpointed_at = self.restored_timesteps = done
        if self.verbose:
            print(f"[sb3-sequel] continuing {self.resume_from} at {done} timesteps")

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:  # after the algorithm's training on the rollouts before
        if self.model.num_timesteps - self._checkpointed_at >= self.checkpoint_freq:
            self.checkpoint()

    def checkpoint(self) -> int:
        """Write a new generation now; returns its number."""
        done = int(self.model.num_timesteps)
        generation = write_checkpoint(self.folder, {"num_timesteps": done}, self.model, extra={"num_timesteps": done})
        self._checkpointed_at, self._wrote = done, True
        if self.verbose:
            print(f"[sb3-sequel] checkpoint {generation} at {done} timesteps: {self.folder}")
        return generation
