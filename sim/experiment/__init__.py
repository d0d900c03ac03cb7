"""The paper's human-in-the-loop experiment, end to end in MuJoCo, and its alpha study.

Every episode is the whole system in lockstep simulated time (:meth:`Controller.run_lockstep`):
the scripted operator (:mod:`sim.operator`) moves the simulated leader, the controller maps it
onto the MuJoCo follower (or the policy drives and the leader mirrors), the recorder
(:class:`copilot.recording.Recorder`) samples the bus into HDF5 demos and takeover clips, and the
policies are trained and fine-tuned by :mod:`policy.train`. Only the clock is simulated: the
episode runs as fast as the CPU allows and is exactly reproducible from its seed.

The protocol (:func:`run_experiment`, ``copilot experiment --task ...``), as in the paper:

1. **warm-up**: the operator records ``warmup`` demonstrations; ACT is trained on them (the base
   policy, Algorithm 1's pi_1 on D0);
2. **baseline**: ``added`` more demonstrations, and a policy trained from scratch on all of them;
3. **copilot**: the base policy is deployed; the operator watches and takes over (HG-DAgger gating,
   :class:`~sim.operator.Gate`), each takeover recorded as a clip, until ``added`` trajectories
   carry an intervention; every ``K`` clips (``finetune_every``; 0: once, at the end) the policy
   is fine-tuned on D0 plus the clips so far and redeployed;
4. **evaluation**: the three policies on the same ``rollouts`` seeds, per stage. A policy that has
   not finished stage 1 within its time is reset to the start of stage 2 by the operator (who
   takes over, completes the grasp and hands back), so stage 2 is scored anyway; "total" is both
   stages by the policy alone;
5. **operator time**: the seconds the operator was in control while collecting the added data.

It writes ``DIR/results.json`` and prints the tables in the layout of the paper's Tables I and
III. Data, checkpoints and an episode log stay under ``DIR``.

Seeds: episode ``i`` of a stream (demos, copilot rollouts, evaluation) has the seed
``SeedSequence([seed, stream, i])``: the scene's randomisation and the operator's noise follow
from it, so every policy is evaluated on the same scenes.

The alpha study (:func:`run_alpha_study`, ``copilot experiment alpha``) has the operator align the
gripper over the Hanoi pole at alpha 2.0 and at 0.5 with the same hand noise, and measures the
lateral and forward RMS deviation in the alignment phase, from the first zero crossing of the
lateral velocity.
"""

from __future__ import annotations

from sim.experiment.alpha import AlphaConfig, alignment_phase, run_alpha_study
from sim.experiment.config import ExperimentConfig, RigConfig, TrainSettings, episode_seed
from sim.experiment.episodes import EpisodeResult, collect_demo, run_rollout
from sim.experiment.protocol import run_experiment
from sim.experiment.recipes import FROZEN_RECIPE, RECIPES, run_recipe_study
from sim.experiment.rig import Rig
from sim.experiment.tables import format_tables

__all__ = [
    "RigConfig",
    "TrainSettings",
    "ExperimentConfig",
    "EpisodeResult",
    "Rig",
    "episode_seed",
    "collect_demo",
    "run_rollout",
    "run_experiment",
    "run_recipe_study",
    "RECIPES",
    "FROZEN_RECIPE",
    "AlphaConfig",
    "run_alpha_study",
    "alignment_phase",
    "format_tables",
]
