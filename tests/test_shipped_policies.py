"""The behaviour policies shipped in cocoa_jax/behavior/policies: cards, dimensions, behaviour, data.

Parametrised over the envs that ship policies (see DATASETS.md for which do); an env without them is
covered by the PolicyNotShippedError tests in test_behavior.py / test_datasets.py.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from cocoa_jax import data
from cocoa_jax.behavior import policy_io
from cocoa_jax.behavior.returns import numpy_policy_returns
from cocoa_jax.data import d4rl_targets
from cocoa_jax.data.tasks import normalized_score
from cocoa_jax.datagen import check_dataset, get_dataset
from cocoa_jax.datagen.generate import load_replay_manifest
from cocoa_jax.envs import cpu

SHIPPED = sorted(p.parent.name for p in policy_io.POLICY_DIR.glob("*/expert.json"))
# every generator version's policy set, the current one first
VERSIONED = [
    (version, env)
    for version, root in policy_io.GENERATOR_VERSIONS.items()
    for env in SHIPPED
    if policy_io.policy_paths(env, "expert", root)[1].is_file()
]

# The first 16 hex digits of a sha256 over every file one version's datasets read, per env: the expert, the
# medium, the replay manifest and its segments' policies, cards included. Pinned before versions 1-5 became
# layers over the next version (policy_io.layer_over), so a layer that resolves to other bytes fails here.
VERSION_DIGESTS = {
    "cocoa_jax-datasets-8": {
        "halfcheetah": "b40fa6ef02b5d5ee",
        "hopper": "31a3d0962b5e42b8",
        "walker2d": "4e6cdb498c0a8242",
    },
    "cocoa_jax-datasets-7": {
        "halfcheetah": "b40fa6ef02b5d5ee",
        "hopper": "31a3d0962b5e42b8",
        "walker2d": "bfe2778f86cb8149",
    },
    "cocoa_jax-datasets-6": {
        "halfcheetah": "b40fa6ef02b5d5ee",
        "hopper": "31a3d0962b5e42b8",
        "walker2d": "be6f91dfb1c0b1e2",
    },
    "cocoa_jax-datasets-5": {
        "halfcheetah": "b40fa6ef02b5d5ee",
        "hopper": "d533fb443c60fc98",
        "walker2d": "be6f91dfb1c0b1e2",
    },
    "cocoa_jax-datasets-4": {
        "halfcheetah": "e77d132f8f67d8dc",
        "hopper": "d533fb443c60fc98",
        "walker2d": "be6f91dfb1c0b1e2",
    },
    "cocoa_jax-datasets-3": {
        "halfcheetah": "e77d132f8f67d8dc",
        "hopper": "423ae95a3382241d",
        "walker2d": "be6f91dfb1c0b1e2",
    },
    "cocoa_jax-datasets-2": {
        "halfcheetah": "dd075a1deacf11c7",
        "hopper": "423ae95a3382241d",
        "walker2d": "bd68c59e390a8354",
    },
    "cocoa_jax-datasets-1": {
        "halfcheetah": "832ab10993b7357f",
        "hopper": "39d67d655fddaaa4",
        "walker2d": "0751a2abc4a68580",
    },
}


def _version_digest(version: str, env: str) -> str:
    root = policy_io.policy_dir_for(version)
    manifest = load_replay_manifest(env, root)
    names = ["expert", "medium"] + [s["policy"] for s in manifest["segments"] if s["policy"] != "random"]
    h = hashlib.sha256()
    for path in (p for name in names for p in policy_io.policy_paths(env, name, root)):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    h.update(json.dumps(manifest, sort_keys=True).encode())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("version", sorted(VERSION_DIGESTS))
def test_every_version_resolves_to_its_own_bytes(version):
    assert {env: _version_digest(version, env) for env in VERSION_DIGESTS[version]} == VERSION_DIGESTS[version]


def test_some_policies_ship_and_fit_the_size_cap():
    assert SHIPPED, "no behaviour policies are shipped"
    assert policy_io.shipped_policy_bytes() < policy_io.MAX_SHIPPED_BYTES


@pytest.mark.parametrize("version,env", VERSIONED)
def test_cards_are_consistent(version, env):
    root = policy_io.policy_dir_for(version)
    expert, e_card = policy_io.load_policy(env, "expert", root)
    medium, m_card = policy_io.load_policy(env, "medium", root)
    gym_env = cpu.make_cpu(env)
    for pol, card in ((expert, e_card), (medium, m_card)):
        assert card.env == env and card.version == "v4" and card.algorithm == "SAC"
        assert pol.obs_dim == gym_env.observation_space.shape[0] and pol.act_dim == gym_env.action_space.shape[0]
        assert card.eval_episodes > 0
        np.testing.assert_allclose(
            card.normalized_score, float(normalized_score(env, card.eval_return_mean)), rtol=1e-6
        )
    gym_env.close()
    assert m_card.training_step < e_card.training_step
    if m_card.generator_version == "cocoa_jax-datasets-1":  # a third of the expert's return, the closest one
        assert 0.2 < m_card.eval_return_mean / e_card.eval_return_mean < 0.5
    else:  # D4RL's medium data mean, scored on enough episodes (behavior.target_select)
        target = d4rl_targets.get_target(f"{env}-medium-v2")
        assert abs(m_card.normalized_score - target.normalized_mean) <= target.return_tolerance
        assert m_card.eval_episodes >= 100
    if "expert rule d4rl_target" in e_card.notes:  # D4RL's expert data mean, scored on enough episodes
        target = d4rl_targets.get_target(f"{env}-expert-v2")
        assert abs(e_card.normalized_score - target.normalized_mean) <= target.return_tolerance
        assert e_card.eval_episodes >= 100
    manifest = json.loads(policy_io.resolve_policy_file(root, f"{env}/replay.json").read_text())
    assert manifest["medium_checkpoint"] == m_card.checkpoint_index
    assert sum(s["steps"] for s in manifest["segments"]) == manifest["buffer_rows"]
    assert manifest["segments"][0]["policy"] == "random"
    for seg in manifest["segments"][1:]:
        _, card = policy_io.load_policy(env, seg["policy"], root)  # every segment's policy ships
        assert card.checkpoint_index == seg["checkpoint"] < m_card.checkpoint_index


@pytest.mark.parametrize("env", SHIPPED)
def test_expert_behaves_like_its_card(env):
    """300 C-MuJoCo steps with sampled actions earn at least half of the card's per-step return."""
    expert, card = policy_io.load_policy(env, "expert")
    ret = numpy_policy_returns(env, expert, episodes=2, seed=7, max_episode_steps=300)
    assert ret.mean() > 0.5 * 0.3 * card.eval_return_mean, (ret, card.eval_return_mean)


# hopper's in the suite; the others' (the same code path on another policy) are slow
@pytest.mark.parametrize("env", [e if e == "hopper" else pytest.param(e, marks=pytest.mark.slow) for e in SHIPPED])
def test_small_medium_dataset_from_the_shipped_policy(env, tmp_path):
    path, source = get_dataset(f"{env}-medium-v2", 3000, tmp_path, progress=False)
    assert source.startswith("generated by cocoa_jax")
    raw = data.load_d4rl_hdf5(path)
    assert raw.observations.shape[0] == 3000
    assert check_dataset(raw, env).ok
