"""The single-plant Gymnasium environments: gymnasium's own checker, registration on `import plants`
in a fresh process, the observation/reward contract, seeding, and refusal of bad actions."""
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import plants  # noqa: F401  registers the ids
from plants.errors import BadInput
from plants.gym_envs import VibrationEnv

REPO = Path(__file__).resolve().parents[1]
IDS = ["avcbench/FIR-v0", "avcbench/ODE-v0", "avcbench/Rig-v0", "avcbench/Perturbed-v0"]


def test_import_plants_runs_the_package_init():
    assert getattr(plants, "__file__", None), (
        "`plants` was imported as a namespace package, so its __init__ (the gymnasium registration) never ran: "
        "the editable install predates plants/__init__.py; reinstall with `pip install -e .`")
    assert set(IDS) <= set(gym.registry)


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_env_checker_passes(env_id):
    env = gym.make(env_id, episode_steps=64).unwrapped
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (200,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (4,)
    np.testing.assert_array_equal(env.action_space.low, -2.0)
    np.testing.assert_array_equal(env.action_space.high, 2.0)


@pytest.mark.parametrize("order", ["plants first", "gymnasium first", "module:id form"])
def test_ids_work_in_a_new_process(order):
    lines = {
        "plants first": "import plants, gymnasium as gym; env = gym.make('avcbench/FIR-v0')",
        "gymnasium first": "import gymnasium as gym; import plants; env = gym.make('avcbench/Perturbed-v0')",
        "module:id form": "import gymnasium as gym; env = gym.make('plants:avcbench/FIR-v0')",
    }
    code = lines[order] + "; o, _ = env.reset(seed=0); o, r, te, tr, _ = env.step(env.action_space.sample()); print(o.shape, r < 0)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(200,)", "True"]


def test_import_plants_does_not_import_gymnasium():
    code = "import sys, plants; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def rollout(env, seed, n=200, action_seed=5):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    obs_list, rew = [obs], []
    for _ in range(n):
        obs, r, _, _, info = env.step(rng.uniform(-0.5, 0.5, 4).astype(np.float32))
        obs_list.append(obs)
        rew.append(r)
    return np.array(obs_list), np.array(rew)


def test_observation_is_newest_first_sensor_history_and_reward_is_minus_sum_of_squares():
    env = VibrationEnv("fir", scenario="sim1", episode_steps=100)
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, 0)
    ys = []
    for _ in range(60):
        obs, r, term, trunc, info = env.step(np.zeros(4, np.float32))
        ys.append(info["sensors_v"])
        assert r == pytest.approx(-float(np.sum(info["sensors_v"] ** 2)), rel=1e-12)
        assert not term
    ys = np.array(ys)[::-1]  # newest first
    np.testing.assert_allclose(obs.reshape(50, 4), ys[:50].astype(np.float32))
    assert np.abs(ys).max() > 1e-3, "the exciter shakes the plant"


def test_fir_env_is_the_fir_plant_driven_by_the_scenario_with_clipped_actions():
    from plants.fir import load_fir_plant

    env = VibrationEnv("fir", scenario="sim1", episode_steps=80)
    env.reset(seed=11)
    x0 = env._x0.copy()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-4, 4, (80, 4))  # half of them beyond the +-2 V limit
    got = np.array([env.step(a)[4]["sensors_v"] for a in actions])
    drive = np.concatenate([x0[:, None], np.clip(actions, -2, 2)], axis=1)[None]
    want = load_fir_plant().simulate(drive)[0]
    np.testing.assert_allclose(got, want, atol=1e-12)


@pytest.mark.parametrize("plant", ["fir", "rig", "perturbed:medium"])
def test_same_seed_same_rollout_other_seed_different(plant):
    env = VibrationEnv(plant, episode_steps=300)
    o1, r1 = rollout(env, seed=7)
    o2, r2 = rollout(env, seed=7)
    o3, r3 = rollout(env, seed=8)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.allclose(r1, r3)


def test_episode_is_truncated_after_episode_steps():
    env = VibrationEnv("fir", episode_steps=5)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]
    with pytest.raises(BadInput, match="reset"):
        env.step(np.zeros(4))


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0]])
def test_nan_action_raises_and_leaves_the_plant_untouched(bad):
    env, ref = VibrationEnv("fir", episode_steps=50), VibrationEnv("fir", episode_steps=50)
    env.reset(seed=1)
    ref.reset(seed=1)
    for e in (env, ref):
        e.step(np.full(4, 0.1))
    with pytest.raises(BadInput, match="NaN or inf"):
        env.step(np.array(bad, dtype=np.float32))
    a, b = env.step(np.full(4, 0.2)), ref.step(np.full(4, 0.2))
    np.testing.assert_array_equal(a[0], b[0])


def test_bad_construction_is_refused_with_a_clear_message():
    with pytest.raises(BadInput, match="unknown plant"):
        VibrationEnv("firr")
    with pytest.raises(BadInput, match="scenario"):
        VibrationEnv("fir", scenario="tones:52,abc")
    with pytest.raises(BadInput, match="episode_steps"):
        VibrationEnv("fir", episode_steps=0)
    with pytest.raises(BadInput, match="4 values"):
        env = VibrationEnv("fir")
        env.reset(seed=0)
        env.step(np.zeros(3))
