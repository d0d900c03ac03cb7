"""Where does a policy's gripper go? Rollouts of a checkpoint traced every 0.5 s (#14's cubes diagnosis).

Runs the protocol's evaluation rollout (stage 1 only: the stage-2 time cut to 0.5 s, unless
``--stage2-s`` gives it more, to see what a policy does after a grasp) on layouts of
the run seed's demonstrations ("seen": the policy was trained on them) and of its evaluation
stream ("unseen"), and records the fingertips' centre (TCP), the target object's position, the
gripper's closure and the closing yaw against the object's, from the task's own accessors, with the expert's phase then (``--goal BODY`` adds that body's position,
the peg of square, say).

    python scripts/trace_rollouts.py CHECKPOINT OUT.json --task cubes --object red_cube --seed 100
    python scripts/trace_rollouts.py CHECKPOINT OUT.json --task square --object nut --goal peg --stage2-s 36 --seed 110

Development seeds only (never 0, 1, 2).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from typing import Any

import numpy as np

import sim.experiment.episodes as episodes
from sim.experiment import RigConfig, episode_seed
from sim.experiment.jobs import _act_policy
from sim.experiment.rig import Rig

EVAL_SEEDS = (0, 1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--task", default="cubes")
    ap.add_argument("--object", default="red_cube", help="the body stage 1 is about")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--seen", type=int, default=3, help="layouts of the first demos")
    ap.add_argument("--unseen", type=int, default=2, help="layouts of the first evaluation rollouts")
    ap.add_argument("--stage1-s", type=float, default=30.0)
    ap.add_argument("--stage2-s", type=float, default=0.5, help="time stage 2 gets [s] (the protocol's: the task's limit)")
    ap.add_argument("--goal", default=None, help="a body traced too (where stage 2 puts the object)")
    ap.add_argument("--operator", default="human")
    args = ap.parse_args()
    if args.seed in EVAL_SEEDS:
        raise SystemExit(f"seed {args.seed} is an evaluation seed; use a development seed")
    trace: list[tuple[Any, ...]] = []
    update = episodes._Goal.update

    def traced(goal: Any, t_s: float) -> bool:  # the goal is judged every step: sample it there
        if not trace or t_s - trace[-1][0] >= 0.5:
            task, data = goal.task, goal.data
            yaw_err = float(task.closing_yaw(data) - task.yaw(data, args.object))
            trace.append(
                (
                    round(t_s, 2),
                    [round(float(v), 4) for v in task.tcp(data)],
                    [round(float(v), 4) for v in task.pos(data, args.object)],
                    round(float(task.closure(data)), 3),
                    round(yaw_err, 3),
                    task.plan(data).key,
                    [round(float(v), 4) for v in task.pos(data, args.goal)] if args.goal else None,
                )
            )
        return update(goal, t_s)

    episodes._Goal.update = traced  # type: ignore[method-assign,assignment]
    rig = Rig(args.task, replace(RigConfig().with_operator(args.operator), stage_limits_s=(args.stage1_s, args.stage2_s)))
    policy = _act_policy(args.checkpoint)
    out = []
    try:
        layouts = [("seen", "demo", i) for i in range(args.seen)] + [("unseen", "eval", i) for i in range(args.unseen)]
        for kind, stream, i in layouts:
            seed = episode_seed(args.seed, stream, i)
            trace.clear()
            r = episodes.run_rollout(rig, policy, seed, mode="eval")
            t = [x for x in trace if x[0] <= args.stage1_s]  # the closest approach is stage 1's
            dist = [float(np.linalg.norm(np.subtract(x[1], x[2]))) for x in t]
            k = int(np.argmin(dist))
            out.append(
                {
                    "kind": kind,
                    "seed": seed,
                    "stage1": r.stage1,
                    "stage2": r.stage2,
                    "sim_s": round(r.sim_s, 2),
                    "min_dist_m": round(dist[k], 4),
                    "at_s": t[k][0],
                    "trace": list(trace),
                }
            )
            print(
                f"{kind} {seed}: stage 1 {r.stage1}, stage 2 {r.stage2}, closest TCP-{args.object} {dist[k]:.3f} m at {t[k][0]} s: {t[k]}",
                flush=True,
            )
    finally:
        policy.close()
    with open(args.out, "w") as f:
        json.dump(
            {
                "command": vars(args),
                "trace_fields": ["t_s", "tcp_m", "object_m", "closure", "closing_yaw_minus_object_yaw_rad", "phase", "goal_m"],
                "rollouts": out,
            },
            f,
        )


if __name__ == "__main__":
    main()
