"""Train BC / CQL / IQL / MOPO / MOBILE, alone or +COCOA, for several seeds at once (one compiled program).

    python -m experiments.train --algo=iql --cocoa --task=hopper-medium-v2 --num_seeds=4 \
        --workdir=runs/iql_cocoa_hopper_medium [--dataset=PATH]

Rerunning the same command in the same --workdir resumes from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
import os

from absl import app, flags

from cocoa_jax import algos
from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig
from experiments.xla_env import (
    DEFAULT_COMPILATION_CACHE,
    use_compilation_cache,
    use_cpu_bf16_fix,
    use_deterministic_gpu_ops,
)

FLAGS = flags.FLAGS
flags.DEFINE_enum("algo", "iql", list(algos.ALGORITHMS), "Base algorithm.")
flags.DEFINE_bool("cocoa", False, "Use COCOA (bilinear networks fed with anchor-seeking anchors).")
flags.DEFINE_enum(
    "anchor_mode",
    "rollout",
    ["rollout", "heuristic"],
    "+COCOA's anchors: rollout (anchor seeking, the method) or heuristic (the ablation without anchor seeking, "
    "COCOA paper Table 2; nothing is fitted).",
)
flags.DEFINE_string("task", "hopper-medium-v2", "D4RL-style task name: <env>-<dataset kind>-<version>.")
flags.DEFINE_string("dataset", None, "An HDF5 file in D4RL layout to use instead of resolving --task.")
flags.DEFINE_integer("dataset_size", None, "Transitions of a generated dataset (default: the recipe's).")
flags.DEFINE_string("workdir", None, "Run directory (checkpoints, logs, plot). Required.")
flags.DEFINE_integer("num_seeds", 4, "Seeds trained side by side (vmapped).")
flags.DEFINE_integer("seed", 0, "Root seed; seed i of the run is derived from it.")
flags.DEFINE_integer(
    "first_seed",
    0,
    "Index of the run's first seed: --num_seeds=1 --first_seed=i reruns seed i "
    "of a multi-seed run alone, with the same results (COCOA models and evaluation included).",
)
flags.DEFINE_integer(
    "epochs", None, "Epochs (default: the algorithm's reference run script's, cocoa_jax.algos.run_defaults)."
)
flags.DEFINE_integer("steps_per_epoch", 1000, "Updates per epoch.")
flags.DEFINE_integer("batch_size", 256, "Batch size per seed.")
flags.DEFINE_integer(
    "eval_episodes", None, "Evaluation episodes per seed (default: the algorithm's reference run script's)."
)
flags.DEFINE_integer("eval_every", 10, "Learning-curve evaluation interval in epochs.")
flags.DEFINE_integer(
    "eval_group",
    None,
    "Learning-curve evaluations batched into one call (scores logged per "
    "group). Default: 10 with the CPU evaluator; with MJX enough for >= 1,024 episodes per call.",
)
flags.DEFINE_integer("last_k", 10, "The score is the mean over the last k epochs' evaluations.")
flags.DEFINE_integer("checkpoint_every", 10, "Checkpoint interval in epochs.")
flags.DEFINE_enum("eval_backend", "auto", ["auto", "mjx", "cpu"], "Evaluation simulator.")
flags.DEFINE_enum(
    "async_eval",
    "auto",
    ["auto", "true", "false"],
    "C MuJoCo evaluation: score each learning-curve group in a background thread while the next epochs train "
    "(the policy on the host's CPU); the scores do not depend on it. auto: when training on an accelerator.",
)
flags.DEFINE_integer("solver_iterations", None, "MJX solver iterations for evaluation (default: the XML's).")
flags.DEFINE_integer("ls_iterations", None, "MJX line-search iterations for evaluation.")
flags.DEFINE_bool("precompute_anchors", True, "+COCOA: compute anchors of all dataset states once.")
flags.DEFINE_bool(
    "normalize_states",
    False,
    "standardise observations by the dataset's mean and std (CORL's BC and TD3+BC; model-free, alone)",
)
flags.DEFINE_bool(
    "fused_head",
    False,
    "+COCOA: the bilinear block's last f/g layer, LayerNorm and product as one custom-VJP function "
    "(NetConfig.fused_head: no [rows, 8192] tensor kept for the backward)",
)
flags.DEFINE_enum(
    "fused_head_impl",
    "jnp",
    ["jnp", "pallas"],
    "+COCOA with --fused_head: jnp (XLA, any backend) or pallas (one Mosaic GPU kernel for the forward and one "
    "for the backward's N-wide pass; Hopper GPUs only)",
)
flags.DEFINE_bool(
    "remat_head",
    False,
    "+COCOA, unfused head: recompute f/g's [rows, 8192] outputs in the backward instead of storing them "
    "(NetConfig.remat_head: less memory, one more forward of f and g)",
)
flags.DEFINE_enum(
    "model_buffer_checkpoint",
    "rows",
    ["rows", "replay"],
    "MOPO / MOBILE: checkpoints hold the model buffer's rows, or the record of its last rollouts, run "
    "again on resume (megabytes instead of gigabytes: to move a run between machines)",
)
flags.DEFINE_integer("replay_rollouts", None, "--model_buffer_checkpoint=replay: rollouts kept (default: automatic)")
flags.DEFINE_string(
    "cocoa_models_from",
    None,
    "+COCOA / MOPO / MOBILE: reuse the models another run (its --workdir) fitted "
    "on the same data with the same --seed, instead of fitting them again; any algorithm.",
)
flags.DEFINE_integer("anchor_horizon", None, "+COCOA anchor-seeking horizon h (default: the paper's).")
flags.DEFINE_enum(
    "anchor_dtype",
    None,
    ["float32", "bfloat16"],
    "+COCOA: the anchor-seeking step's networks (seeker, elites) in this dtype (default float32, the reference; "
    "bfloat16 is faster where the step runs per update, MOBILE+COCOA's penalty).",
)
flags.DEFINE_float("expectile", None, "IQL expectile tau (default 0.7, 0.6 with COCOA).")
flags.DEFINE_float("temperature", None, "IQL beta / CQL temperature.")
flags.DEFINE_float("cql_weight", None, "CQL alpha (conservative weight).")
flags.DEFINE_float("actor_lr", None, "Actor learning rate.")
flags.DEFINE_float("critic_lr", None, "Critic learning rate.")
flags.DEFINE_float(
    "penalty_coef",
    None,
    "MOPO lambda / MOBILE beta (default: per task, alone from the Kit / MOBILE configs, +COCOA from the paper).",
)
flags.DEFINE_integer("rollout_length", None, "MOPO/MOBILE model rollout length h_r (default: per task).")
flags.DEFINE_integer("rollout_batch_size", None, "MOPO/MOBILE start states per model rollout (default 50,000).")
flags.DEFINE_integer("rollout_every", None, "MOPO/MOBILE updates between model rollouts (default 1000).")
flags.DEFINE_integer("retain_epochs", None, "MOPO/MOBILE model buffer size in rollouts (default 5).")
flags.DEFINE_float("real_ratio", None, "MOPO/MOBILE share of dataset rows in a batch (default 0.05).")
flags.DEFINE_integer("num_samples", None, "MOBILE next-state samples per elite for the penalty (default 10).")
flags.DEFINE_float("alpha", None, "Fixed SAC temperature when --auto_alpha=false.")
flags.DEFINE_enum(
    "auto_alpha", None, ["true", "false"], "Learn the SAC temperature (default: the algorithm's / task's)."
)
flags.DEFINE_enum(
    "kit_termination",
    None,
    ["true", "false"],
    "MOPO/MOBILE rollouts: OfflineRL-Kit's termination functions (true, default) or the env's own rule (false).",
)
flags.DEFINE_integer(
    "dynamics_max_epochs", None, "Cap on dynamics epochs (default: early stop only; the Kit's MOBILE uses 30)."
)
flags.DEFINE_bool(
    "dynamics_revert_each_epoch",
    True,
    "Dynamics ensembles: after every epoch each member restarts from its best weights, as COCOA's code does "
    "(default); false: OfflineRL-Kit's upstream training, which keeps training them and takes the best weights "
    "once, at the end.",
)
flags.DEFINE_enum(
    "matmul_precision",
    "default",
    ["default", "float32", "tensorfloat32", "bfloat16"],
    "Float32 matmul precision of the training epochs (updates and model rollouts; default: TF32 on a GPU). "
    "The models' fit, the anchors and the evaluation keep the default.",
)
flags.DEFINE_bool(
    "layernorm",
    False,
    "LayerNorm after every hidden ReLU of the MLPs (the post-bilinear MLP with "
    "--cocoa). Off: OfflineRL-Kit's networks and the authors' --layernorm default; on: the paper's "
    "'all with layer normalisation' reading.",
)
flags.DEFINE_enum(
    "compute_dtype",
    "float32",
    ["float32", "bfloat16"],
    "Network trunk compute dtype: float32 (reference) or bfloat16 (mixed precision; GPU).",
)
flags.DEFINE_bool(
    "deterministic_gpu",
    False,
    "XLA:GPU deterministic reductions/scatters (MJX physics is "
    "otherwise not run-to-run reproducible on a GPU; slower).",
)
flags.DEFINE_string(
    "compilation_cache",
    DEFAULT_COMPILATION_CACHE,
    "JAX's persistent compilation cache directory "
    "(a resumed or repeated run loads its compiled programs from it); '' turns it off.",
)
flags.DEFINE_integer("stop_after", None, "Return after this many epochs (resume later with the same command).")
flags.DEFINE_float(
    "time_budget_s",
    None,
    "Return, resumable, before this many seconds of this call are spent "
    "(COCOA fitting included; the pending curve evaluation and the last save come on top).",
)


def build_config():
    from cocoa_jax.train import TrainConfig

    overrides = {}
    for name in (
        "expectile",
        "temperature",
        "cql_weight",
        "actor_lr",
        "critic_lr",
        "anchor_horizon",
        "anchor_dtype",
        "penalty_coef",
        "rollout_length",
        "rollout_batch_size",
        "rollout_every",
        "retain_epochs",
        "real_ratio",
        "num_samples",
        "alpha",
        "auto_alpha",
        "kit_termination",
    ):
        value = getattr(FLAGS, name)
        if value in ("true", "false"):
            value = value == "true"
        if value is not None:
            field_names = {f.name for f in dataclasses.fields(algos.CONFIGS[FLAGS.algo])}
            if name not in field_names:
                raise app.UsageError(f"--{name} does not apply to --algo={FLAGS.algo}")
            overrides[name] = value
    if FLAGS.layernorm:
        net = algos.paper_config(FLAGS.algo, FLAGS.task, cocoa=FLAGS.cocoa).net_config()
        overrides["net"] = dataclasses.replace(net, layernorm=True)
    return TrainConfig(
        algo=FLAGS.algo,
        task=FLAGS.task,
        cocoa=FLAGS.cocoa,
        anchor_mode=FLAGS.anchor_mode,
        algo_overrides=tuple(sorted(overrides.items())),
        cocoa_models_from=FLAGS.cocoa_models_from,
        **run_fields(),
    )


def run_fields() -> dict:
    """The TrainConfig fields the flags set for any algorithm (not the algorithm, variant, task, the
    algorithm's own overrides or a models source): what a sweep's cells share."""
    return dict(
        num_seeds=FLAGS.num_seeds,
        seed=FLAGS.seed,
        first_seed=FLAGS.first_seed,
        epochs=FLAGS.epochs,
        steps_per_epoch=FLAGS.steps_per_epoch,
        batch_size=FLAGS.batch_size,
        eval_episodes=FLAGS.eval_episodes,
        eval_every=FLAGS.eval_every,
        eval_group=FLAGS.eval_group,
        last_k=FLAGS.last_k,
        checkpoint_every=FLAGS.checkpoint_every,
        eval_backend=FLAGS.eval_backend,
        async_eval={"auto": None, "true": True, "false": False}[FLAGS.async_eval],
        solver_iterations=FLAGS.solver_iterations,
        ls_iterations=FLAGS.ls_iterations,
        precompute_anchors=FLAGS.precompute_anchors,
        dataset=FLAGS.dataset,
        dataset_size=FLAGS.dataset_size,
        compute_dtype=FLAGS.compute_dtype,
        fused_head=FLAGS.fused_head,
        fused_head_impl=FLAGS.fused_head_impl,
        remat_head=FLAGS.remat_head,
        matmul_precision=FLAGS.matmul_precision,
        cocoa_pipeline=CocoaPipelineConfig(
            dynamics_max_epochs=FLAGS.dynamics_max_epochs,
            dynamics_revert_each_epoch=FLAGS.dynamics_revert_each_epoch,
        ),
        normalize_states=FLAGS.normalize_states,
        model_buffer_checkpoint=FLAGS.model_buffer_checkpoint,
        replay_rollouts=FLAGS.replay_rollouts,
    )


def main(argv):
    del argv
    if FLAGS.workdir is None:
        raise app.UsageError("--workdir is required")
    set_up_process()
    try:
        cfg = build_config()
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    from cocoa_jax.data import DatasetError
    from cocoa_jax.train import train

    try:
        if cfg.dataset is None:
            generate_dataset(cfg.task)
        summary = train(cfg, FLAGS.workdir, stop_after=FLAGS.stop_after, time_budget_s=FLAGS.time_budget_s)
    except DatasetError as e:  # a bad or mismatched dataset: the message names file, key and expectation
        raise SystemExit(f"error: {e}") from None
    if not summary["complete"]:
        where = (
            f"before the {summary['stopped_before']}" if "stopped_before" in summary else f"at epoch {summary['epoch']}"
        )
        print(f"stopped {where}; rerun the same command to resume")
        return
    print(format_summary(summary))


def set_up_process() -> None:
    """What the process-wide flags set before any training: deterministic GPU ops, XLA:CPU's bf16 fix, the
    persistent compilation cache, quieter absl logs."""
    if FLAGS.deterministic_gpu:
        logging.info("XLA_FLAGS=%s", use_deterministic_gpu_ops())
    if FLAGS.compute_dtype == "bfloat16":  # its policy also runs on XLA:CPU (evaluation)
        logging.info("XLA_FLAGS=%s", use_cpu_bf16_fix())
    use_compilation_cache(FLAGS.compilation_cache)
    logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every save at INFO


def command_line(module: str, argv: list[str]) -> str:
    """``python -m module`` with ``argv``'s arguments, for a result's record: absolute paths (machine-specific)
    as <FLAG>."""
    args = []
    for arg in argv[1:]:
        name, sep, value = arg.partition("=")
        args.append(f"{name}=<{name.lstrip('-')}>" if sep and os.path.isabs(value) else arg)
    return " ".join([f"python -m {module}", *args])


def generate_dataset(task: str) -> None:
    """The task's generated file (--dataset_size), made now if missing: a first-use generation collects in
    parallel here, in the main process (a guarded __main__), not inside training."""
    from cocoa_jax.datagen.registry import default_workers, get_dataset

    get_dataset(task, size=FLAGS.dataset_size, workers=default_workers(FLAGS.dataset_size))


def format_summary(summary: dict) -> str:
    name = f"{summary['algo']}{'+COCOA' if summary['cocoa'] else ''}"
    lines = [
        f"{name} on {summary['task']}: last-{summary['last_k']} normalised score "
        f"{summary['last_k_score_mean']:.1f} ± {summary['last_k_score_std']:.1f}"
    ]
    lines += [f"  seed {i}: {s:.1f}" for i, s in enumerate(summary["last_k_score_per_seed"])]
    lines.append(
        f"  best over evaluations (CORL's 'best'): {summary['best_score_mean']:.1f} ± {summary['best_score_std']:.1f}"
    )
    t, calls = summary["timings"], summary["calls"]
    speed = summary["updates_per_s_per_seed"]
    lines.append(
        f"  time{f' over {calls} calls' if calls > 1 else ''}: compile {t['compile_s']:.0f} s, "
        f"train {t['train_s']:.0f} s{f' ({speed:.0f} updates/s per seed)' if speed else ''}, "
        f"eval {t['eval_s']:.0f} s (waited for {t['eval_wait_s']:.0f} s), anchors {t['anchors_s']:.0f} s, "
        f"frozen models {t['cocoa_fit_s']:.0f} s, checkpoints {t.get('save_s', 0.0):.0f} s, "
        f"set-up {t.get('setup_s', 0.0):.0f} s; "
        f"wall-clock {summary['wall_s']:.0f} s, "
        f"{100 * summary['eval_share']:.0f} % of it waiting for evaluation"
    )
    return "\n".join(lines)


def cli() -> None:
    """The ``cocoa-train`` console script (pyproject.toml): absl parses the flags, then runs ``main``."""
    from experiments import cli as _cli

    _cli.run(main, __name__)


if __name__ == "__main__":
    cli()
