"""Generate the D4RL-style datasets, replay-check them and write the DATASETS.md table data.

  python -m experiments.make_datasets --envs=halfcheetah,hopper,walker2d \
      --kinds=random,medium,medium-replay,expert,medium-expert --out=datasets_out --workers=15

Datasets go to --out (default: the cache, cocoa_jax.datagen.our_dataset_dir()); the summary table
(transitions, episodes, mean ± std normalised return; plus any local D4RL file's numbers) goes to
<out>/dataset_table.json and <out>/dataset_table.md.
"""

import json
import logging
import multiprocessing
import pathlib
import time

from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_list("envs", ["halfcheetah", "hopper", "walker2d"], "envs")
flags.DEFINE_list("kinds", ["random", "medium", "medium-replay", "expert", "medium-expert"], "dataset kinds")
flags.DEFINE_integer("size", None, "transitions per dataset (default 1M; medium-replay: the buffer's size)")
flags.DEFINE_integer("seed", 0, "collection seed")
flags.DEFINE_integer("num_envs", 16, "C MuJoCo envs stepped together per dataset")
flags.DEFINE_string("out", None, "output folder (default: the cocoa_jax dataset cache)")
flags.DEFINE_integer("workers", 1, "datasets generated in parallel processes")
flags.DEFINE_integer(
    "collect_workers",
    None,
    "processes collecting one dataset (default: one per core up to 8 "
    "for >= 200k rows; used only with --workers=1); the files do not depend on it",
)
flags.DEFINE_bool("check", True, "run the replay check on every dataset")
flags.DEFINE_string("policy_dir", None, "behaviour policies to collect with (default: the shipped ones)")
flags.DEFINE_string(
    "generator_version",
    None,
    "an earlier dataset recipe, e.g. cocoa_jax-datasets-1 (default: the current one; see DATASETS.md)",
)
flags.DEFINE_string("d4rl_dir", None, "folder of real D4RL files to summarise next to ours (optional)")


def _collect_workers() -> int:
    if FLAGS.workers > 1:  # datasets already run in pool workers, which may not start processes of their own
        return 1
    from cocoa_jax.datagen.registry import default_workers

    return default_workers(FLAGS.size) if FLAGS.collect_workers is None else FLAGS.collect_workers


def _one(task):
    from cocoa_jax.datagen import check_dataset, dataset_summary, get_dataset

    t0 = time.time()
    path, source = get_dataset(
        task,
        FLAGS.size,
        FLAGS.out,
        progress=FLAGS.workers == 1,
        seed=FLAGS.seed,
        num_envs=FLAGS.num_envs,
        prefer_d4rl=False,
        policy_dir=FLAGS.policy_dir,
        workers=_collect_workers(),
        generator_version=FLAGS.generator_version,
    )
    row = {"task": task, "path": str(path), "source": source, "generate_s": round(time.time() - t0, 1)}
    row |= dataset_summary(path)
    if FLAGS.check:
        r = check_dataset(path, dynamics_rows=1000)
        row |= {
            "replay_check": r.ok,
            "replay_rows": r.rows_checked,
            "replay_max_obs_error": r.max_obs_error,
            "replay_max_next_obs_error": r.max_next_obs_error,
        }
    return row


def main(_):
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from cocoa_jax.data import find_d4rl_file
    from cocoa_jax.datagen import dataset_summary, our_dataset_dir

    tasks = [f"{e}-{k}-v2" for e in FLAGS.envs for k in FLAGS.kinds]
    if FLAGS.workers > 1:
        with multiprocessing.get_context("fork").Pool(FLAGS.workers) as pool:
            rows = pool.map(_one, tasks)
    else:
        rows = [_one(t) for t in tasks]
    for row in rows:
        d4rl = find_d4rl_file(row["task"], FLAGS.d4rl_dir) if FLAGS.d4rl_dir else None
        if d4rl is not None:
            row["d4rl"] = dataset_summary(d4rl)
    out = pathlib.Path(FLAGS.out) if FLAGS.out else our_dataset_dir()
    (out / "dataset_table.json").write_text(json.dumps(rows, indent=1))
    lines = [
        "| task | transitions | episodes | normalised return (mean ± std) | replay check | generate s | D4RL file |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        d = r.get("d4rl")
        ref = (
            f"{d['transitions']} / {d['episodes']} / {d['normalized_mean']:.1f} ± {d['normalized_std']:.1f}"
            if d
            else "—"
        )
        lines.append(
            f"| {r['task']} | {r['transitions']} | {r['episodes']} | {r['normalized_mean']:.1f} ± "
            f"{r['normalized_std']:.1f} | {'pass' if r.get('replay_check') else 'not run/failed'} | "
            f"{r['generate_s']} | {ref} |"
        )
    (out / "dataset_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    app.run(main)
