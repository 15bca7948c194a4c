"""Train one behaviour policy run (online SAC in MJX) and optionally ship expert/medium/replay policies.

  python -m experiments.train_behavior --env=hopper --out=runs/behavior/hopper --ship

Writes <out>/{config.json, train_log.jsonl, checkpoints/ckpt_XXXX.{npz,json}, state/}; a killed run
started again with the same flags resumes from <out>/state (saved every --state_every_s seconds). With --ship, also
evaluates every checkpoint in C MuJoCo and writes cocoa_jax/behavior/policies/<env>/ (see DATASETS.md).
--ship_only re-runs the selection on an existing run directory.
"""

import dataclasses
import json
import logging
import time

from absl import app, flags

from experiments.xla_env import use_deterministic_gpu_ops

FLAGS = flags.FLAGS
flags.DEFINE_enum("env", "hopper", ["halfcheetah", "hopper", "walker2d"], "env to train on")
flags.DEFINE_string("out", None, "run directory (default runs/behavior/<env>)")
flags.DEFINE_integer("seed", 0, "SAC seed")
flags.DEFINE_integer("total_steps", 1_000_000, "env steps over all envs")
flags.DEFINE_integer("num_envs", 64, "vectorised MJX envs")
flags.DEFINE_integer("updates_per_step", None, "SAC updates per vector env step (default: num_envs, i.e. UTD 1)")
flags.DEFINE_list(
    "updates_schedule",
    [],
    "UNTIL:UPDATES pairs, e.g. 51200:32: chunks starting before env step UNTIL make UPDATES updates per vector "
    "step, later ones --updates_per_step (SACConfig.updates_schedule)",
)
flags.DEFINE_integer("random_steps", 10_240, "uniform-random warm-up env steps")
flags.DEFINE_integer("checkpoint_every", 10_240, "env steps between checkpoints")
flags.DEFINE_integer("buffer_size", 1_000_000, "replay capacity")
flags.DEFINE_integer("solver_iterations", None, "MJX solver iterations for training (default: the XML's)")
flags.DEFINE_integer("ls_iterations", None, "MJX line-search iterations for training (default: the XML's)")
flags.DEFINE_float(
    "state_every_s",
    60.0,
    "seconds between resumable run states (orbax, in <out>/state; "
    "saved after the first chunk past the interval, and after the last chunk)",
)
flags.DEFINE_integer("state_every", None, "instead of --state_every_s: checkpoints between resumable run states")
flags.DEFINE_integer("stop_after", None, "return after this many chunks (the run stays resumable)")
flags.DEFINE_integer("eval_episodes", 0, "in-training MJX eval episodes (0: off)")
flags.DEFINE_integer("eval_every", 10, "checkpoints between in-training MJX evaluations")
flags.DEFINE_bool(
    "deterministic_gpu",
    False,
    "XLA:GPU deterministic reductions/scatters (MJX physics is "
    "otherwise not run-to-run reproducible on a GPU; slower).",
)
flags.DEFINE_bool("ship", False, "after training, evaluate in C MuJoCo and ship expert/medium/replay policies")
flags.DEFINE_bool("ship_only", False, "skip training; select and ship from an existing --out")
flags.DEFINE_integer("ship_episodes", 10, "C MuJoCo screening episodes per checkpoint")
flags.DEFINE_enum(
    "medium_rule",
    "d4rl_target",
    ["d4rl_target", "third_of_expert"],
    "medium checkpoint: the one matching D4RL v2's medium statistics (generator version 2), or the one "
    "closest to a third of the expert's return (version 1)",
)
flags.DEFINE_integer("medium_candidates", 6, "d4rl_target: checkpoints nearest the target scored in full")
flags.DEFINE_bool(
    "medium_replay_window",
    False,
    "d4rl_target: medium candidates only among checkpoints whose buffer is within 20 % of D4RL's "
    "medium-replay size (the others' medium-replay files cannot pass)",
)
flags.DEFINE_integer(
    "medium_min_episodes", 100, "d4rl_target (medium and expert): least sampled-action episodes per candidate"
)
flags.DEFINE_float(
    "medium_max_se", 1.0, "d4rl_target (medium and expert): more episodes until the standard error (points) is below"
)
flags.DEFINE_enum(
    "expert_rule",
    "final",
    ["final", "d4rl_target"],
    "expert checkpoint: the final one (D4RL's 'trained to completion'), or the one matching D4RL v2's expert "
    "statistics (return ±3 points, episode length ±20 %)",
)
flags.DEFINE_integer("expert_candidates", 6, "expert_rule=d4rl_target: checkpoints nearest the target scored in full")
flags.DEFINE_bool("keep_expert", False, "ship only medium and its replay sequence; keep the shipped expert")
flags.DEFINE_bool("keep_medium", False, "ship only the expert; keep the shipped medium and its replay sequence")
flags.DEFINE_integer("medium_checkpoint", None, "ship this checkpoint as the medium (skips the medium rule)")
flags.DEFINE_enum(
    "replay_points",
    "midpoints",
    ["midpoints", "endpoints"],
    "replay checkpoints shipped: the middle of equal ranges of [0, medium) (version 2), or evenly from 0 (version 1)",
)
flags.DEFINE_bool(
    "reuse_evals", False, "keep the run's cpu_eval.json from an earlier --ship; screen only checkpoints it lacks"
)
flags.DEFINE_integer("replay_sequence", 8, "checkpoints shipped for medium-replay regeneration")
flags.DEFINE_integer("expert_checkpoint", None, "ship this checkpoint as the expert (default: --expert_rule's)")
flags.DEFINE_string("policy_dir", None, "where to ship (default cocoa_jax/behavior/policies)")


def _schedule(pairs: list[str]) -> tuple[tuple[int, int], ...]:
    try:
        return tuple((int(a), int(b)) for a, b in (p.split(":") for p in pairs))
    except ValueError:
        msg = f"--updates_schedule={','.join(pairs)}: expected UNTIL:UPDATES pairs, e.g. 51200:32"
        raise app.UsageError(msg) from None


def main(_):
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if FLAGS.deterministic_gpu:
        logging.info("XLA_FLAGS=%s", use_deterministic_gpu_ops())
    from cocoa_jax.behavior import sac, select, target_select

    out = FLAGS.out or f"runs/behavior/{FLAGS.env}"
    if not FLAGS.ship_only:
        cfg = sac.SACConfig(
            env=FLAGS.env,
            seed=FLAGS.seed,
            total_steps=FLAGS.total_steps,
            num_envs=FLAGS.num_envs,
            updates_per_step=FLAGS.updates_per_step or FLAGS.num_envs,
            updates_schedule=_schedule(FLAGS.updates_schedule),
            random_steps=FLAGS.random_steps,
            checkpoint_every=FLAGS.checkpoint_every,
            buffer_size=FLAGS.buffer_size,
            solver_iterations=FLAGS.solver_iterations,
            ls_iterations=FLAGS.ls_iterations,
            eval_episodes=FLAGS.eval_episodes,
            eval_every=FLAGS.eval_every,
        )
        logging.info("SAC config: %s", json.dumps(dataclasses.asdict(cfg)))
        t0 = time.time()

        def log_fn(line):
            keys = ("checkpoint", "env_step", "wall_s", "train_return", "eval_stochastic_mean", "critic_loss", "alpha")
            logging.info(
                " ".join(
                    f"{k}={line[k]:.4g}" if isinstance(line[k], float) else f"{k}={line[k]}" for k in keys if k in line
                )
            )

        every = dict(state_every=FLAGS.state_every) if FLAGS.state_every else dict(state_every_s=FLAGS.state_every_s)
        sac.train(cfg, out, log_fn, stop_after=FLAGS.stop_after, **every)
        logging.info("%s: training wall-clock %.1f s (compile included)", FLAGS.env, time.time() - t0)
    if FLAGS.ship or FLAGS.ship_only:
        t0 = time.time()
        result = select.select_and_ship(
            out,
            FLAGS.env,
            policy_dir=FLAGS.policy_dir,
            episodes=FLAGS.ship_episodes,
            replay_sequence=FLAGS.replay_sequence,
            expert_checkpoint=FLAGS.expert_checkpoint,
            medium_rule=FLAGS.medium_rule,
            target_rule=target_select.TargetRule(
                candidates=FLAGS.medium_candidates,
                min_episodes=FLAGS.medium_min_episodes,
                max_standard_error=FLAGS.medium_max_se,
                replay_window=FLAGS.medium_replay_window,
            ),
            keep_expert=FLAGS.keep_expert,
            expert_rule=FLAGS.expert_rule,
            expert_target_rule=target_select.TargetRule(
                candidates=FLAGS.expert_candidates,
                min_episodes=FLAGS.medium_min_episodes,
                max_standard_error=FLAGS.medium_max_se,
            ),
            replay_points=FLAGS.replay_points,
            medium_checkpoint=FLAGS.medium_checkpoint,
            reuse_evals=FLAGS.reuse_evals,
            keep_medium=FLAGS.keep_medium,
        )
        logging.info("shipped in %.1f s: %s", time.time() - t0, json.dumps(result, indent=1))


if __name__ == "__main__":
    app.run(main)
