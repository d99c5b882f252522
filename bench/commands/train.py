"""avcbench train AGENT --plant P [--steps N] [--seed S] [--out CKPT] [--resume] [--set KEY=VALUE ...]
[--rerun FILE] [--json]

Trains ddpg, td3, sac, ppo or reinforce (agents/NAME.py) on a plant. Writes the training checkpoint CKPT (config,
networks, optimizers, counters), the actor file beside it (X.pt for CKPT X.ckpt: what
``avcbench evaluate PATH`` runs) and the learning curve (X.curve.csv, X.curve.png). Progress bar on
stderr. Checkpoints are written atomically: Ctrl-C leaves the last complete one. ``--resume`` continues
CKPT under its own config (only --steps and --max-minutes may change; another --set, --plant or --seed is
refused). With ``loop_radius_max`` set, the summary's ``shield`` counts this run's steps across the bound
by what the shield did with them (a last stderr line says the same); without it, ``shield`` is null."""
from __future__ import annotations

import click

from bench.cliutil import emit_json, info

AGENTS = {"ddpg": ("agents.ddpg", "DDPGConfig"), "td3": ("agents.td3", "TD3Config"),
          "sac": ("agents.sac", "SACConfig"), "ppo": ("agents.ppo", "PPOConfig"),
          "reinforce": ("agents.reinforce", "ReinforceConfig")}


def _parse_sets(cls, sets) -> dict:
    """``--set KEY=VALUE`` items -> {KEY: value} (JSON where it parses). A KEY given again overrides the
    earlier value (so a settings file can be followed by a change), and a line on stderr says so. For an
    integer setting a whole number written as a float (``total_steps=4e6``) is taken as that integer; a
    fraction is left for the config check to refuse."""
    import dataclasses
    import json

    from plants.errors import BadInput

    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for item in sets:
        key, eq, val = item.partition("=")
        if not eq or key not in fields:
            raise BadInput(f"--set {item!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        try:
            value = json.loads(val)
        except json.JSONDecodeError:
            value = val
        default = fields[key].default
        if (isinstance(default, int) and not isinstance(default, bool) and isinstance(value, float)
                and value.is_integer()):
            value = int(value)
        if key in out and out[key] != value:
            info(f"--set {key} given again: {value!r} overrides {out[key]!r}")
        out[key] = value
    return out


@click.command(name="train")
@click.argument("agent")
@click.option("--plant", default="fir", show_default=True, help="Plant to train on (perturbed:TIER: a member per row).")
@click.option("--steps", default=None, type=int, help="Plant-steps (transitions over all rows) to train for.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of networks, env and exploration.")
@click.option("--out", "out", default=None, type=click.Path(dir_okay=False), help="Checkpoint path [runs/AGENT-PLANT-sSEED.ckpt].")
@click.option("--resume", is_flag=True, help="Continue from --out (networks, optimizers, counters; the replay buffer refills).")
@click.option("--set", "sets", multiple=True, help="Override a config field, e.g. --set gamma=0.9 (repeatable; "
              "a field given again: the last value wins, and stderr says so).")
@click.option("--max-minutes", default=None, type=float, help="Stop after this much training wall time.")
@click.option("--rerun", "rerun_file", default=None, type=click.Path(dir_okay=False), help="Log the curve to a rerun recording (.rrd).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print the training summary as JSON.")
def command(agent, plant, steps, seed, out, resume, sets, max_minutes, rerun_file, quiet, as_json):
    """Train an RL agent (ddpg, td3, sac, ppo, reinforce) on a plant."""
    import dataclasses
    import importlib
    from pathlib import Path

    from plants.errors import BadInput
    from plants.registry import parse_plant_name

    if agent not in AGENTS:
        raise BadInput(f"unknown agent {agent!r}; accepted: {', '.join(AGENTS)}")
    parse_plant_name(plant)
    if steps is not None and steps <= 0:
        raise BadInput(f"--steps must be > 0, got {steps}")
    mod_name, cls_name = AGENTS[agent]
    mod = importlib.import_module(mod_name)
    cls = getattr(mod, cls_name)
    set_kw = _parse_sets(cls, sets)
    kw = dict(set_kw, plant=plant, seed=seed)
    if steps is not None:
        kw["total_steps"] = steps
    if max_minutes is not None:
        kw["max_wall_s"] = 60.0 * max_minutes
    out = Path(out or f"runs/{agent}-{plant.replace(':', '_').replace('/', '_')}-s{seed}.ckpt")
    if resume:
        from agents.rl_common import config_from_dict, load_checkpoint

        ck = load_checkpoint(out, agent)
        saved = dict(ck["config"])
        saved.update({k: v for k, v in kw.items() if k in ("total_steps", "max_wall_s")})
        cfg = config_from_dict(cls, saved, where=str(out))
        # a resumed run continues the checkpoint's own config: a different value asked for here would
        # otherwise be dropped without a word, or give a run that no single config describes
        ctx = click.get_current_context()
        asked = dict(set_kw, **{k: kw[k] for k in ("plant", "seed")
                                if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE})
        wanted = dataclasses.asdict(config_from_dict(cls, {**saved, **asked}, where="--set"))
        differ = [f"{k}={asked[k]!r} (checkpoint: {getattr(cfg, k)!r})" for k in asked
                  if wanted[k] != dataclasses.asdict(cfg)[k]]
        if differ:
            raise BadInput(f"--resume continues {out} with its own config, and {'; '.join(differ)} differs: "
                           "leave it out, or train a new --out")
    else:
        cfg = cls(**kw)
    mod.check_config(cfg)   # a bad setting is refused here, before the run is announced
    from plants.fileio import check_writable

    check_writable(out, "--out")   # the checkpoint, actor file and curve go beside it: refused before training
    if rerun_file:
        check_writable(rerun_file, "--rerun")
    info(f"training {agent} on {plant}, seed {seed} -> {out}")
    result = mod.train(cfg, out, resume=resume, progress=not quiet, rerun=rerun_file)
    info(f"wrote {result['checkpoint']}, {result['actor_file']} ({result['wall_s']:.0f} s, "
         f"{result['steps_per_s']:.3g} steps/s, {result['updates_per_s']:.3g} updates/s)")

    def when(t):
        return "never" if t is None else f"{t['plant_steps'] / 1e6:.2f} M plant-steps, {t['wall_s']} s"
    info(f"periodic sim1 evaluations: the paper's worst cells (peak >= 62.24 %, RMS >= 49.1 %) first met at "
         f"{when(result.get('time_to_threshold'))}; every cell of Tables 1 and 2 at {when(result.get('time_to_tables'))}")
    if as_json:
        emit_json(result)
