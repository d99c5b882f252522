"""Suite files: the shipped suites parse into the grids they promise, and every kind of bad suite is
refused before anything runs, with the file and the offending line."""
from __future__ import annotations

import textwrap

import pytest

from agents import registry
from bench.suite import load_suite
from plants.errors import BadInput

CONTRACT_CONTROLLERS = ["none", "fxlms", "fxlms-fb", "lqr", "lqg", "bound", "ddpg", "td3", "sac", "ppo",
                        "ddpg-dr", "td3-dr"]


def write(tmp_path, text: str, name: str = "s.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


GOOD = """
evaluation: {seconds: 1, warmup: 0.5}
grids:
  - controllers: [none]
    plants: [fir]
    scenarios: [sim1]
    seeds: [0]
"""


def refused(path, line: int, *words):
    with pytest.raises(BadInput) as exc:
        load_suite(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}:"), msg
    for w in words:
        assert w in msg, msg
    return msg


def test_ci_suite_covers_every_contract_controller_on_fir_rig_the_perturbed_tiers_and_fir_broadband():
    s = load_suite("ci")
    labels = [c.label for c in s.controllers]
    assert [c for c in labels if c in CONTRACT_CONTROLLERS] == CONTRACT_CONTROLLERS   # the contract's, in order
    assert set(labels) - set(CONTRACT_CONTROLLERS) == {"fxlms-id", "reinforce", "reinforce-bb"}   # our extensions
    assert {"fir", "rig", "ode", "fir-broadband"} <= set(s.plants)
    assert {p.split(":")[1] for p in s.plants if p.startswith("perturbed:")} == {"easy", "medium", "hard"}
    assert set(s.scenarios) == {"sim1", "exp2", "exp3", "noise"}
    assert not any(c.label == "lqr" and c.plant == "rig" for c in s.cells)   # lqr is simulation-only
    assert all(c.evaluation.seconds == 10 and c.evaluation.warmup == 2 for c in s.cells)
    assert len(s.cells) == len(set(s.cells))


@pytest.mark.parametrize("name", ["full", "robustness", "sim2real", "sim2real-rl", "dr", "pure-rl", "pure-ddpg",
                                  "reinforce", "pure-td3-sac"])
def test_the_other_shipped_suites_parse(name):
    s = load_suite(name)
    assert s.cells and s.name == name


def test_robustness_suite_has_32_fixed_members_per_tier():
    s = load_suite("robustness")
    for tier in ("easy", "medium", "hard"):
        members = {p for p in s.plants if p.startswith(f"perturbed:{tier}:")}
        assert members == {f"perturbed:{tier}:{k}" for k in range(32)}


def test_full_suite_retrains_the_agents_over_three_training_seeds():
    s = load_suite("full")
    trained = [c for c in s.controllers if c.train]
    assert {c.train.agent for c in trained} == {"ddpg", "td3", "sac", "ppo"}
    assert all(c.train_seeds == (0, 1, 2) and c.train.steps > 0 for c in trained)


def test_a_grid_is_the_product_of_its_lists_and_duplicates_run_once(tmp_path):
    p = write(tmp_path, """
        grids:
          - controllers: [none]
            plants: [fir, {perturbed: medium, members: 2, first: 5}]
            scenarios: [sim1, noise]
            seeds: {first: 3, count: 2}
          - controllers: [none]
            plants: [fir]
            scenarios: [sim1]
            seeds: [3]
        """)
    s = load_suite(p)
    assert len(s.cells) == 3 * 2 * 2
    assert s.plants == ["fir", "perturbed:medium:5", "perturbed:medium:6"]
    assert sorted({c.seed for c in s.cells}) == [3, 4]


def test_a_misspelt_key_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, GOOD.replace("scenarios:", "scenaros:"))
    refused(p, 5, "unknown key 'scenaros'", "did you mean 'scenarios'")


def test_a_misspelt_evaluation_key_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, "evaluation:\n  seconds: 1\n  warmpu: 2\n" + GOOD.split("\n", 2)[2])
    refused(p, 3, "unknown key 'warmpu'")


def test_an_unknown_controller_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, GOOD.replace("controllers: [none]", "controllers:\n      - none\n      - fxlsm"))
    refused(p, 5, "unknown controller 'fxlsm'")


def test_an_unknown_plant_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, GOOD.replace("plants: [fir]", "plants: [fir, rigg]"))
    refused(p, 4, "unknown plant 'rigg'")


def test_an_unknown_scenario_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, GOOD.replace("scenarios: [sim1]", "scenarios: [sim9]"))
    refused(p, 5, "unknown scenario 'sim9'")


def test_an_unknown_tier_is_refused(tmp_path):
    p = write(tmp_path, GOOD.replace("plants: [fir]", "plants: [{perturbed: brutal, members: 3}]"))
    refused(p, 4, "unknown perturbation tier 'brutal'")


@pytest.mark.parametrize("key,line", [("controllers", 3), ("plants", 4), ("scenarios", 5), ("seeds", 6)])
def test_an_empty_list_is_refused_as_an_empty_grid(tmp_path, key, line):
    import re

    p = write(tmp_path, re.sub(rf"{key}: \[[^\]]*\]", f"{key}: []", GOOD))
    refused(p, line, "empty")


def test_a_suite_without_any_grid_is_refused(tmp_path):
    p = write(tmp_path, "evaluation: {seconds: 1}\n")
    refused(p, 1, "no grid")


def test_dr_suite_trains_both_arms_with_one_recipe_and_budget_differing_only_in_the_training_plant():
    s = load_suite("dr")
    trained = {c.label: c for c in s.controllers if c.train}
    assert set(trained) == {"ddpg@fir", "ddpg@easy", "td3@fir", "td3@easy"}
    for agent in ("ddpg", "td3"):
        nominal, robust = trained[f"{agent}@fir"].train, trained[f"{agent}@easy"].train
        assert (nominal.plant, robust.plant) == ("fir", "perturbed:easy")
        assert nominal.steps == robust.steps and nominal.settings == robust.settings
        assert nominal.settings["select"] == "final"     # no checkpoint selection on evaluation runs
        assert trained[f"{agent}@fir"].train_seeds == (0, 1, 2)


def test_training_settings_reach_the_train_command_and_key_the_cache(tmp_path, monkeypatch):
    from bench import runner

    p = write(tmp_path, """
        define:
          plain: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0]}}
          tuned: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: {gamma: 0.9, bc_teacher_options: {effort_weight: 0.3}}}}
        grids:
          - {controllers: [plain, tuned], plants: [fir], scenarios: [sim1]}
        """)
    s = load_suite(p)
    plain, tuned = (c.train for c in s.controllers)
    assert "set" not in plain.as_dict()                 # earlier caches keep their keys
    assert tuned.as_dict()["set"] == {"bc_teacher_options": {"effort_weight": 0.3}, "gamma": 0.9}
    seen = {}

    def fake_run(cmd, **kw):
        seen["cmd"] = cmd
        raise RuntimeError("stop here")

    monkeypatch.setattr(runner.subprocess, "run", fake_run)
    res = runner.train_job({"train": tuned.as_dict(), "seed": 0, "out": str(tmp_path / "t.pt")})
    assert not res["ok"] and "stop here" in res["error"]
    cmd = seen["cmd"]
    assert cmd[cmd.index("--set") + 1] == 'bc_teacher_options={"effort_weight": 0.3}'
    assert "gamma=0.9" in cmd


def test_a_suite_training_job_leaves_a_loadable_actor_file_and_its_checkpoint(tmp_path):
    from agents.mlp import load_actor
    from bench import runner

    train = {"agent": "ddpg", "plant": "fir", "steps": 400,
             "set": {"num_envs": 4, "learning_starts": 80, "batch_size": 16, "buffer_size": 2000,
                     "critic_warmup_updates": 2, "eval_every_steps": 0, "threads": 1, "reward_scale": 20.0, "curve_every_steps": 80,
                     "select": "final"}}
    out = tmp_path / "ddpg-s0.pt"
    res = runner.train_job({"train": train, "seed": 0, "out": str(out)})
    assert res["ok"], res
    actor, meta = load_actor(out)                      # an actor file, not the training checkpoint
    assert meta["agent"] == "ddpg" and meta["provenance"]["config"]["num_envs"] == 4
    assert out.with_suffix(".ckpt").is_file() and out.with_suffix(".curve.csv").is_file()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no temporary left


def test_an_unknown_training_setting_is_refused(tmp_path):
    p = write(tmp_path, """
        define:
          mine: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: {gama: 0.9}}}
        grids:
          - {controllers: [mine], plants: [fir], scenarios: [sim1]}
        """)
    refused(p, 2, "unknown ddpg setting", "gama")


def test_a_training_setting_out_of_its_range_is_refused_at_load_time(tmp_path):
    p = write(tmp_path, """
        define:
          mine: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: {gamma: 1.5}}}
        grids:
          - {controllers: [mine], plants: [fir], scenarios: [sim1]}
        """)
    refused(p, 2, "define.mine.train.set: gamma must be in (0, 1], got 1.5")


def test_a_zero_training_budget_is_refused(tmp_path):
    p = write(tmp_path, """
        define:
          mine: {train: {agent: ddpg, plant: fir, steps: 0, seeds: [0]}}
        grids:
          - {controllers: [mine], plants: [fir], scenarios: [sim1]}
        """)
    refused(p, 2, "training budget")


def test_an_unknown_agent_to_train_is_refused(tmp_path):
    p = write(tmp_path, """
        define:
          mine: {train: {agent: dqn, plant: fir, steps: 10, seeds: [0]}}
        grids:
          - {controllers: [mine], plants: [fir], scenarios: [sim1]}
        """)
    refused(p, 2, "unknown agent 'dqn'")


@pytest.mark.parametrize("seeds", ["[-1]", "[0, 0]", "[a]", "{count: 0}"])
def test_bad_seed_lists_are_refused(tmp_path, seeds):
    p = write(tmp_path, GOOD.replace("seeds: [0]", f"seeds: {seeds}"))
    with pytest.raises(BadInput, match=rf"^{p}:6:"):
        load_suite(p)


def test_bad_evaluation_numbers_are_refused(tmp_path):
    p = write(tmp_path, GOOD.replace("seconds: 1", "seconds: 0"))
    refused(p, 1, "seconds must be > 0")


def test_a_duplicate_key_is_refused(tmp_path):
    p = write(tmp_path, GOOD.replace("    seeds: [0]", "    seeds: [0]\n    seeds: [1]"))
    refused(p, 7, "duplicate key 'seeds'")


def test_a_merge_key_gives_defaults_that_the_arms_own_settings_override(tmp_path):
    p = write(tmp_path, """
        define:
          base: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: &r {gamma: 0.95, n_step: 50}}}
          longer: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: &l {<<: *r, gamma: 0.99}}}
          wider: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0], set: {<<: [*l, *r], batch_size: 256}}}
        grids:
          - {controllers: [base, longer, wider], plants: [fir], scenarios: [sim1]}
        """)
    base, longer, wider = (c.train.settings for c in load_suite(p).controllers)
    assert base == {"gamma": 0.95, "n_step": 50}
    assert longer == {"gamma": 0.99, "n_step": 50}                      # its own key wins
    assert wider == {"gamma": 0.99, "n_step": 50, "batch_size": 256}    # the first merged mapping wins


def test_shipped_pure_ddpg_arms_are_their_parents_recipe_with_the_named_changes():
    arms = {c.label: c.train.settings for c in load_suite("pure-ddpg").controllers if c.train}
    parent = arms["ddpg-crn-g99-aos1@fir"]
    assert arms["ddpg-crn-g99-aos1-b256-r9998@fir"] == {**parent, "batch_size": 256, "loop_radius_max": 0.9998}
    assert {k: v for k, v in parent.items() if k not in ("gamma", "actor_obs_scale")} == \
        {k: v for k, v in arms["ddpg-crn@fir"].items() if k != "gamma"}


def test_td3_and_sac_train_the_best_pure_ddpg_recipe_with_the_same_budget():
    """Side by side means one recipe: the pure-td3-sac arms are pure-ddpg's best arm, agent swapped;
    SAC, which explores by its own policy, without the drive-noise settings only."""
    best = next(c for c in load_suite("pure-ddpg").controllers if c.label == "ddpg-crn-g99-aos1-b256-r9998@fir")
    arms = {c.label.split("-")[0]: c for c in load_suite("pure-td3-sac").controllers if c.train}
    assert set(arms) == {"ddpg", "td3", "sac"}
    for agent, arm in arms.items():
        assert arm.train.agent == agent and arm.train.plant == best.train.plant
        assert arm.train.steps == best.train.steps and arm.train_seeds == best.train_seeds
    assert arms["ddpg"].train.settings == best.train.settings     # the same cache key as pure-ddpg's arm
    assert arms["td3"].train.settings == best.train.settings
    explore = {k for k in best.train.settings if k.startswith("explore_")}
    assert explore == {"explore_white_v", "explore_sigma_init_v", "explore_sigma_end_v"}
    assert arms["sac"].train.settings == {k: v for k, v in best.train.settings.items() if k not in explore}


def test_a_merge_of_a_non_mapping_and_a_duplicate_beside_a_merge_are_refused(tmp_path):
    p = write(tmp_path, GOOD + "define:\n  x: {<<: [1, 2]}\n")
    refused(p, 8, "merge key (<<) takes a mapping")
    p = write(tmp_path, GOOD + "define:\n  x: &a {train: 1}\n  y: {<<: *a, seeds: 1, seeds: 2}\n")
    refused(p, 9, "duplicate key 'seeds'")


def test_invalid_yaml_is_refused_with_its_line(tmp_path):
    p = write(tmp_path, GOOD.replace("plants: [fir]", "plants: [fir"))
    with pytest.raises(BadInput, match="not valid YAML"):
        load_suite(p)


def test_an_unknown_suite_name_lists_the_shipped_suites():
    with pytest.raises(BadInput, match="shipped suites: .*ci"):
        load_suite("no-such-suite")


def test_a_floor_on_a_cell_the_suite_does_not_run_is_refused(tmp_path):
    p = write(tmp_path, GOOD + "floors:\n  - {controller: none, plant: rig, scenario: sim1, metric: worst_peak_pct, min: 0}\n")
    refused(p, 8, "no such cell")


def test_a_floor_with_an_unknown_metric_is_refused(tmp_path):
    p = write(tmp_path, GOOD + "floors:\n  - {controller: none, plant: fir, scenario: sim1, metric: best, min: 0}\n")
    refused(p, 8, "unknown floor metric 'best'")


@pytest.fixture
def ghost(monkeypatch):
    """A built-in name whose module does not exist in this version (like a controller in progress)."""
    monkeypatch.setitem(registry.BUILTIN, "ghost", "agents.ghost_not_written_yet:Ghost")
    return "ghost"


def test_a_missing_controller_is_unavailable_unless_the_suite_requires_all(tmp_path, ghost):
    p = write(tmp_path, GOOD.replace("[none]", "[none, ghost]"))
    s = load_suite(p)
    assert "not available" in s.unavailable["ghost"]
    assert "none" not in s.unavailable
    p2 = write(tmp_path, "require_all: true\n" + GOOD.replace("[none]", "[none, ghost]"), "s2.yaml")
    refused(p2, 5, "ghost", "require_all")   # line 2 is blank
