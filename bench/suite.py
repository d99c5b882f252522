"""Benchmark suites: controllers x plants x scenarios x seeds, read from YAML and validated strictly.

A suite file (``bench/suites/NAME.yaml``; ``avcbench bench NAME`` or ``avcbench bench PATH.yaml``)::

    description: what the suite is for           # optional
    require_all: false     # true: a controller that is not available (module or shipped policy
                           # missing) is refused before anything runs; false: its cells are
                           # reported as "unavailable" and the rest runs
    evaluation:            # defaults for every grid (each grid may override any of them)
      seconds: 10          # scored seconds after the warm-up
      warmup: 2            # discarded seconds
      model: fir           # design model handed to model-based controllers
    define:                # optional named controller variants (the label is the table row name)
      fxlms@ode: {controller: fxlms, model: ode}
      ddpg-retrained: {train: {agent: ddpg, plant: fir, steps: 200000, seeds: [0, 1, 2]}}
    grids:                 # the cells are the union of these products (duplicates run once)
      - controllers: [none, fxlms, fxlms@ode]
        plants: [fir, rig, {perturbed: medium, members: 4}]   # perturbed:medium:0 .. :3
        scenarios: [sim1, exp2]
        seeds: [0]                                             # or {first: 0, count: 8}
      - controllers: [none, fxlms]      # batched members: one closed-loop run per tier (see below)
        plants: [{perturbed: hard, members: 32, first: 0, batch: true}]
        scenarios: [sim1]
      - controllers: [fxlms]            # simulation vs emulated experiment (NMSE of the signals)
        plants: [rig]
        scenarios: [sim1]
        sim_vs_experiment: fir
    leaderboard:           # optional: where the tables of this suite go (under leaderboard/)
      page: README.md
      results: results.json
      figures: figures
      psd: [{plant: fir, scenario: sim1}]   # Figure-10 style PSD of the leading controller
      study: robustness    # optional: a study page (bench.studies) instead of the generic tables
    floors:                # optional: scores the shipped controllers must keep (``--check``)
      - {controller: fxlms, plant: fir, scenario: sim1, metric: worst_peak_pct, min: 40}

Instead of ``grids`` a suite may give one grid's keys (controllers/plants/scenarios/seeds) at the top.

**Batched perturbed members** (``batch: true``, or ``batch: N`` for runs of at most N members): the
members of the entry are evaluated together, one batched closed loop per run, by
``bench.evaluate.evaluate(controller, plant="perturbed:TIER", seed=FIRST, batch=N)``, in which batch
row r is plant member FIRST + r *and* exciter seed FIRST + r. Each member still gets its own cell and
record (``perturbed:TIER:K``); its evaluation seed is K, the exciter seed it was scored with. The
members must be consecutive (a count, or a list of consecutive seeds), and the grid must not give
``seeds`` (a batched member's exciter seed is its member seed). A run is cached and resumed as a
whole: when any member of a run is missing, the whole run is repeated.

**Simulation vs experiment** (``sim_vs_experiment: SIM_PLANT``, with ``plants: [rig]``): each cell runs
its controller on SIM_PLANT and on ``rig`` with the same drive (``bench.sim2real.sim_vs_experiment``);
the record holds the rig result and the NMSE of the sensor and actuator signals between the two.

Everything is checked before a cell runs: an unknown key (a typo), an unknown controller, plant or
scenario, an empty list, a zero training budget, a seed list that is not a list of integers >= 0, more
than ``MAX_CELLS`` cells — each raises ``BadInput`` naming the file and line.
"""
from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from plants.errors import BadInput

SUITE_DIR = Path(__file__).resolve().parent / "suites"
TRAINABLE_AGENTS = ("ddpg", "td3", "sac", "ppo", "reinforce")
FLOOR_METRICS = ("worst_peak_pct", "mean_peak_pct", "worst_rms_pct", "mean_rms_pct", "bound_fraction")

TOP_KEYS = ("name", "description", "require_all", "evaluation", "define", "grids", "leaderboard", "floors",
            "controllers", "plants", "scenarios", "seeds")
GRID_KEYS = ("controllers", "plants", "scenarios", "seeds", "evaluation", "sim_vs_experiment")
EVAL_KEYS = ("seconds", "warmup", "model")
DEFINE_KEYS = ("controller", "model", "options", "train")
TRAIN_KEYS = ("agent", "plant", "steps", "seeds", "set")
PERTURBED_KEYS = ("perturbed", "members", "first", "batch")
SEED_KEYS = ("first", "count")
LEADERBOARD_KEYS = ("page", "results", "figures", "title", "psd", "study")
STUDIES = ("robustness", "sim2real")
PSD_KEYS = ("plant", "scenario")
FLOOR_KEYS = ("controller", "plant", "scenario", "metric", "min")
DEFAULT_EVAL = {"seconds": 30.0, "warmup": 5.0, "model": "fir"}
MAX_CELLS = 100_000  # cells of one suite (and seeds or members of one entry); the shipped ones have < 5,000


# ---------------------------------------------------------------- YAML with line numbers

class LDict(dict):
    """A mapping from the suite file that remembers its line and each key's line (1-based)."""

    line: int = 0
    key_lines: dict


class LList(list):
    """A sequence from the suite file that remembers its line and each item's line (1-based)."""

    line: int = 0
    item_lines: list


class _LineLoader(yaml.SafeLoader):
    """PyYAML's safe loader, recording node marks and refusing duplicate keys; YAML merge keys
    (``<<: *anchor``) give defaults that the mapping's own keys override."""


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _construct_mapping(loader, node):
    out = LDict()
    out.line = node.start_mark.line + 1
    out.key_lines = {}
    merged: dict = {}
    merged_lines: dict = {}
    own = []
    for key_node, value_node in node.value:
        if key_node.tag != _MERGE_TAG:
            own.append((key_node, value_node))
            continue
        # `<<: *a` or `<<: [*a, *b]`: where several give a key, the first one listed wins (YAML 1.1)
        sources = value_node.value if isinstance(value_node, yaml.SequenceNode) else [value_node]
        for source in sources:
            if not isinstance(source, yaml.MappingNode):
                raise BadInput(f"{loader.name}:{source.start_mark.line + 1}: a merge key (<<) takes a mapping "
                               f"or a list of mappings")
            value = loader.construct_object(source, deep=True)
            for key, item in value.items():
                if key not in merged:
                    merged[key] = item
                    merged_lines[key] = value.key_lines.get(key, value.line)
    out.update(merged)
    out.key_lines.update(merged_lines)
    seen = set()
    for key_node, value_node in own:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, str):
            raise BadInput(f"{loader.name}:{key_node.start_mark.line + 1}: keys must be names, got {key!r}")
        if key in seen:
            raise BadInput(f"{loader.name}:{key_node.start_mark.line + 1}: duplicate key {key!r}")
        seen.add(key)
        out[key] = loader.construct_object(value_node, deep=True)
        out.key_lines[key] = key_node.start_mark.line + 1
    return out


def _construct_sequence(loader, node):
    out = LList(loader.construct_object(child, deep=True) for child in node.value)
    out.line = node.start_mark.line + 1
    out.item_lines = [child.start_mark.line + 1 for child in node.value]
    return out


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)


def load_yaml(path: Path) -> Any:
    """Parse ``path`` into LDict/LList/scalars; syntax errors become ``BadInput`` with the line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise BadInput(f"suite file {path}: not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r})") from None
    except OSError as exc:
        raise BadInput(f"suite file {path}: cannot read it ({exc.strerror})") from None
    try:
        loader = _LineLoader(text)
    except yaml.reader.ReaderError as exc:  # a control character: the file is not text
        line = text.count("\n", 0, exc.position) + 1
        raise BadInput(f"{path}:{line}: not valid YAML (character #x{exc.character:04x}: {exc.reason})") from None
    loader.name = str(path)
    try:
        return loader.get_single_data()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else 0
        raise BadInput(f"{path}:{line}: not valid YAML ({exc.problem or exc.context})") from None
    finally:
        loader.dispose()


# ---------------------------------------------------------------- the suite's objects

@dataclass(frozen=True)
class EvalSettings:
    """How every cell of a grid is evaluated: ``seconds`` scored after ``warmup`` s; ``model`` is the
    design model given to model-based controllers."""

    seconds: float
    warmup: float
    model: str

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "warmup": self.warmup, "model": self.model}


@dataclass(frozen=True)
class TrainSpec:
    """Retrain ``agent`` from scratch on ``plant`` for ``steps`` environment steps (``avcbench train``)."""

    agent: str
    plant: str
    steps: int
    settings_json: str = ""
    """Config overrides (``avcbench train --set KEY=VALUE``) as a JSON object with sorted keys; "" = none."""

    @property
    def settings(self) -> dict:
        import json

        return json.loads(self.settings_json) if self.settings_json else {}

    def as_dict(self) -> dict:
        d = {"agent": self.agent, "plant": self.plant, "steps": self.steps}
        if self.settings_json:       # absent when empty, so that earlier training caches keep their keys
            d["set"] = self.settings
        return d


@dataclass(frozen=True)
class ControllerSpec:
    """One leaderboard row: ``label`` (the row name) built as registry ``name`` (or trained by
    ``train``), with an optional design ``model`` override and controller ``options``."""

    label: str
    name: str | None
    model: str | None = None
    options: tuple = ()          # sorted (key, value) pairs, hashable
    train: TrainSpec | None = None
    train_seeds: tuple = ()

    def as_dict(self) -> dict:
        return {"label": self.label, "name": self.name, "model": self.model, "options": dict(self.options),
                "train": self.train.as_dict() if self.train else None}


@dataclass(frozen=True)
class BatchSpec:
    """The batched run a perturbed member belongs to: members ``first`` .. ``first + size - 1`` of
    ``tier`` in one closed loop (row r: member first + r, exciter seed first + r)."""

    tier: str
    first: int
    size: int

    def as_dict(self) -> dict:
        return {"tier": self.tier, "first": self.first, "size": self.size}

    @property
    def plant(self) -> str:
        """The plant name that ``evaluate`` runs the batch on."""
        return f"perturbed:{self.tier}"


@dataclass(frozen=True)
class Cell:
    """One evaluation: a controller (for trained ones: one training seed) on one plant under one
    scenario with one evaluation seed. ``batch``: the batched run it is scored in (perturbed members
    only); ``compare``: the simulation plant of a simulation-vs-experiment cell (plant ``rig``)."""

    controller: ControllerSpec
    plant: str
    scenario: str
    seed: int
    evaluation: EvalSettings
    train_seed: int | None = None
    batch: BatchSpec | None = None
    compare: str | None = None

    def describe(self) -> dict:
        """JSON-safe description; with the code version it is what the cache key hashes. (``batch``
        and ``compare`` appear only when set, so the keys of plain cells are those of earlier versions.)"""
        d = {"controller": self.controller.as_dict(), "train_seed": self.train_seed, "plant": self.plant,
             "scenario": self.scenario, "seed": self.seed, "evaluation": self.evaluation.as_dict()}
        if self.batch is not None:
            d["batch"] = self.batch.as_dict()
        if self.compare is not None:
            d["sim_vs_experiment"] = self.compare
        return d

    @property
    def label(self) -> str:
        return self.controller.label

    def title(self) -> str:
        t = f"{self.label}" + (f"[t{self.train_seed}]" if self.train_seed is not None else "")
        return f"{t} / {self.plant} / {self.scenario} / seed {self.seed}"


@dataclass(frozen=True)
class Floor:
    """A score a controller must keep: ``metric`` of (controller, plant, scenario) >= ``min``."""

    controller: str
    plant: str
    scenario: str
    metric: str
    min: float
    where: str = ""   # "file:line", for messages


@dataclass
class LeaderboardSpec:
    page: str = "README.md"
    results: str = "results.json"
    figures: str = "figures"
    title: str = ""
    psd: list = field(default_factory=list)   # [(plant, scenario)]
    study: str | None = None                  # "robustness" | "sim2real": bench.studies writes the page


@dataclass
class Suite:
    """A validated suite: ``cells`` in file order, ``unavailable`` maps a controller label to the reason
    it cannot be built in this version (only when ``require_all`` is false)."""

    name: str
    path: Path
    description: str
    require_all: bool
    cells: list
    controllers: list            # ControllerSpec, in first-use order
    leaderboard: LeaderboardSpec
    floors: list
    unavailable: dict

    @property
    def plants(self) -> list:
        return list(dict.fromkeys(c.plant for c in self.cells))

    @property
    def scenarios(self) -> list:
        return list(dict.fromkeys(c.scenario for c in self.cells))


# ---------------------------------------------------------------- availability of controllers

def controller_status(name: str) -> str | None:
    """None when controller ``name`` can be built here; else why not ("not available ...").
    Raises ``BadInput`` for a name that no registry knows (a typo) or an actor file that cannot be read."""
    from agents import registry

    if name in registry._EXTRA:
        return None
    if name in registry.BUILTIN:
        module = registry.BUILTIN[name].partition(":")[0]
        if importlib.util.find_spec(module) is None:
            return f"controller module {module} is not available in this version"
        return None
    if name in registry.POLICIES:
        path = registry.policy_path(name)
        return None if path.is_file() else f"no shipped policy {name!r} ({path.name} is missing)"
    if name in registry._external():
        return None
    if name.endswith(".pt") or Path(name).is_file():
        if not Path(name).is_file():
            return f"checkpoint {name} does not exist"
        from agents.mlp import load_actor

        load_actor(name)   # a damaged file raises BadInput here, not in every cell
        return None
    raise BadInput(f"unknown controller {name!r}; accepted: {', '.join(registry.controller_names())}, "
                   "or a path to an actor file")


def training_status() -> str | None:
    """None when ``avcbench train`` exists in this version, else why not."""
    if importlib.util.find_spec("bench.commands.train") is None:
        return "training (`avcbench train`) is not available in this version"
    return None


# ---------------------------------------------------------------- parsing

class _Parser:
    def __init__(self, path: Path):
        self.path = path

    def err(self, line: int, msg: str) -> BadInput:
        return BadInput(f"{self.path}:{line}: {msg}")

    def mapping(self, value, line: int, what: str, keys: tuple, required: tuple = ()) -> LDict:
        if not isinstance(value, dict):
            raise self.err(line, f"{what} must be a mapping, got {_kind(value)}")
        for k in value:
            if k not in keys:
                hint = _close(k, keys)
                raise self.err(value.key_lines.get(k, line), f"unknown key {k!r} in {what}"
                               + (f" (did you mean {hint!r}?)" if hint else "") + f"; accepted: {', '.join(keys)}")
        for k in required:
            if k not in value:
                raise self.err(getattr(value, "line", line), f"{what} needs the key {k!r}")
        return value

    def seq(self, value, line: int, what: str) -> LList:
        if not isinstance(value, list):
            raise self.err(line, f"{what} must be a list, got {_kind(value)}")
        if not value:
            raise self.err(getattr(value, "line", line), f"{what} is empty: the grid would have no cells")
        return value

    @staticmethod
    def item_line(seq, i: int, default: int) -> int:
        lines = getattr(seq, "item_lines", None)
        return lines[i] if lines else default

    def number(self, value, line: int, what: str, minimum: float, strict: bool) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.err(line, f"{what} must be a number, got {value!r}")
        ok = value > minimum if strict else value >= minimum
        if not ok or value != value or value in (float("inf"), float("-inf")):
            raise self.err(line, f"{what} must be {'>' if strict else '>='} {minimum:g}, got {value!r}")
        return float(value)

    def integer(self, value, line: int, what: str, minimum: int, maximum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.err(line, f"{what} must be an integer >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            raise self.err(line, f"{what} must be at most {maximum:,}, got {value!r}")
        return int(value)

    def name(self, value, line: int, what: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.err(line, f"{what} must be a name, got {value!r}")
        return value.strip()

    # -- pieces

    def evaluation(self, value, line: int, base: dict) -> dict:
        out = dict(base)
        if value is None:
            return out
        m = self.mapping(value, line, "evaluation", EVAL_KEYS)
        for k, v in m.items():
            kl = m.key_lines[k]
            if k == "seconds":
                out[k] = self.number(v, kl, "evaluation.seconds", 0, strict=True)
            elif k == "warmup":
                out[k] = self.number(v, kl, "evaluation.warmup", 0, strict=False)
            else:
                out[k] = self.plant_name(v, kl, "evaluation.model")
        return out

    def plant_name(self, value, line: int, what: str) -> str:
        from plants.registry import parse_plant_name

        name = self.name(value, line, what)
        try:
            kind, args = parse_plant_name(name)
        except BadInput as exc:
            raise self.err(line, str(exc)) from None
        if kind == "fir" and args.get("path"):
            if not Path(args["path"]).is_file():
                raise self.err(line, f"plant {name!r}: plant file {args['path']} does not exist")
            from plants.fir import load_plant_file

            try:
                load_plant_file(args["path"])   # a damaged file is refused here, not in every cell
            except BadInput as exc:
                raise self.err(line, f"plant {name!r}: {exc}") from None
        return name

    def plants(self, value, line: int) -> list:
        """Plant names, or (name, BatchSpec) pairs for batched perturbed members."""
        from plants.perturb import TIERS

        items = self.seq(value, line, "plants")
        out = []
        for i, item in enumerate(items):
            il = self.item_line(items, i, line)
            if isinstance(item, dict):
                m = self.mapping(item, il, "a perturbed-plant entry", PERTURBED_KEYS, required=("perturbed", "members"))
                tier = m["perturbed"]
                if tier not in TIERS:
                    raise self.err(m.key_lines["perturbed"], f"unknown perturbation tier {tier!r}; accepted: {', '.join(TIERS)}")
                members = m["members"]
                ml = m.key_lines["members"]
                if isinstance(members, list):
                    if not members:
                        raise self.err(ml, "members is empty: the grid would have no cells")
                    if "first" in m:
                        raise self.err(m.key_lines["first"], "first goes with a member count, not a member list")
                    seeds = [self.integer(s, self.item_line(members, j, ml), "a member seed", 0)
                             for j, s in enumerate(members)]
                else:
                    count = self.integer(members, ml, "members", 1, MAX_CELLS)
                    first = self.integer(m.get("first", 0), m.key_lines.get("first", ml), "first", 0)
                    seeds = list(range(first, first + count))
                if "batch" in m:
                    out += self.batched(tier, seeds, m["batch"], m.key_lines["batch"])
                    continue
                out += [f"perturbed:{tier}:{s}" for s in seeds]
            else:
                out.append(self.plant_name(item, il, "a plant"))
            if len(out) > MAX_CELLS:
                raise self.err(il, f"plants names more than {MAX_CELLS:,} plants")
        return out

    def batched(self, tier: str, seeds: list, batch, line: int) -> list:
        """(plant, BatchSpec) per member: consecutive members in runs of at most ``batch`` rows."""
        if batch is False:
            return [f"perturbed:{tier}:{s}" for s in seeds]
        if batch is True:
            size = len(seeds)
        else:
            size = self.integer(batch, line, "batch (true, false, or the most members per run)", 1)
        if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
            raise self.err(line, f"batched members must be consecutive (row r of a run is member first + r), "
                           f"got {seeds}")
        out = []
        for start in range(0, len(seeds), size):
            chunk = seeds[start:start + size]
            spec = BatchSpec(tier, chunk[0], len(chunk))
            out += [(f"perturbed:{tier}:{s}", spec) for s in chunk]
        return out

    def scenarios(self, value, line: int) -> list:
        from plants.scenarios import make_scenario

        items = self.seq(value, line, "scenarios")
        out = []
        for i, item in enumerate(items):
            il = self.item_line(items, i, line)
            name = self.name(item, il, "a scenario")
            try:
                make_scenario(name)
            except BadInput as exc:
                raise self.err(il, str(exc)) from None
            out.append(name)
        return out

    def seeds(self, value, line: int, what: str = "seeds") -> list:
        if isinstance(value, dict):
            m = self.mapping(value, line, what, SEED_KEYS, required=("count",))
            count = self.integer(m["count"], m.key_lines["count"], f"{what}.count", 1, MAX_CELLS)
            first = self.integer(m.get("first", 0), m.key_lines.get("first", line), f"{what}.first", 0)
            return list(range(first, first + count))
        items = self.seq(value, line, what)
        out = [self.integer(s, self.item_line(items, i, line), f"a seed in {what}", 0) for i, s in enumerate(items)]
        if len(set(out)) != len(out):
            raise self.err(getattr(items, "line", line), f"{what} lists a seed twice: {out}")
        return out

    def define(self, value, line: int) -> dict:
        m = self.mapping(value, line, "define", tuple(value) if isinstance(value, dict) else ())
        out = {}
        for label, spec in m.items():
            kl = m.key_lines[label]
            d = self.mapping(spec, kl, f"define.{label}", DEFINE_KEYS)
            if ("controller" in d) == ("train" in d):
                raise self.err(kl, f"define.{label} needs exactly one of 'controller' or 'train'")
            model = self.plant_name(d["model"], d.key_lines["model"], f"define.{label}.model") if "model" in d else None
            options = d.get("options", {}) or {}
            if not isinstance(options, dict):
                raise self.err(d.key_lines["options"], f"define.{label}.options must be a mapping")
            opts = tuple(sorted((str(k), _plain(v)) for k, v in options.items()))
            if "controller" in d:
                name = self.name(d["controller"], d.key_lines["controller"], f"define.{label}.controller")
                out[label] = (ControllerSpec(label, name, model, opts), d.key_lines["controller"])
            else:
                tl = d.key_lines["train"]
                t = self.mapping(d["train"], tl, f"define.{label}.train", TRAIN_KEYS, required=("agent", "plant", "steps", "seeds"))
                agent = t["agent"]
                if agent not in TRAINABLE_AGENTS:
                    raise self.err(t.key_lines["agent"], f"unknown agent {agent!r} to train; accepted: {', '.join(TRAINABLE_AGENTS)}")
                plant = self.plant_name(t["plant"], t.key_lines["plant"], f"define.{label}.train.plant")
                steps = t["steps"]
                if isinstance(steps, bool) or not isinstance(steps, int) or steps <= 0:
                    raise self.err(t.key_lines["steps"], f"define.{label}.train.steps is the training budget: "
                                   f"an integer > 0, got {steps!r}")
                tseeds = self.seeds(t["seeds"], t.key_lines["seeds"], f"define.{label}.train.seeds")
                settings = t["set"] if "set" in t else {}
                if not isinstance(settings, dict):
                    raise self.err(t.key_lines["set"], f"define.{label}.train.set must be a mapping of config fields")
                known = _train_fields(agent)
                bad = sorted(set(map(str, settings)) - known)
                if bad:
                    raise self.err(t.key_lines["set"], f"define.{label}.train.set: unknown {agent} setting(s) "
                                   f"{', '.join(bad)}")
                try:
                    _check_train_settings(agent, plant, steps, _jsonable(settings))
                except BadInput as exc:
                    raise self.err(t.key_lines["set"], f"define.{label}.train.set: {exc}") from None
                sets = json.dumps(_jsonable(settings), sort_keys=True) if settings else ""
                out[label] = (ControllerSpec(label, None, model, opts, TrainSpec(agent, plant, steps, sets),
                                             tuple(tseeds)), tl)
        return out

    def controllers(self, value, line: int, defined: dict) -> list:
        items = self.seq(value, line, "controllers")
        out = []
        for i, item in enumerate(items):
            il = self.item_line(items, i, line)
            name = self.name(item, il, "a controller")
            if name in defined:
                out.append((defined[name][0], il))
                continue
            try:
                controller_status(name)   # raises BadInput for a name no registry knows, or a damaged actor file
            except BadInput as exc:
                raise self.err(il, str(exc)) from None
            out.append((ControllerSpec(name, name), il))
        return out


def _train_fields(agent: str) -> set:
    """The config fields ``avcbench train AGENT --set`` accepts."""
    import dataclasses

    from bench.commands.train import AGENTS

    mod, cls = AGENTS[agent]
    return {f.name for f in dataclasses.fields(getattr(importlib.import_module(mod), cls))}


def _check_train_settings(agent: str, plant: str, steps: int, settings: dict) -> None:
    """The agent's own checks on an arm's settings (``check_config``: types and ranges), at load time,
    so that a bad value stops the suite before any training rather than failing in a worker."""
    from agents.rl_common import config_from_dict
    from bench.commands.train import AGENTS

    mod_name, cls = AGENTS[agent]
    mod = importlib.import_module(mod_name)
    mod.check_config(config_from_dict(getattr(mod, cls), {**settings, "plant": plant, "total_steps": steps}))


def _jsonable(v):
    """LDict/LList (the line-tracking YAML nodes) -> plain dicts and lists."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    return v


def _plain(v):
    """LDict/LList -> plain, hashable-ready JSON values."""
    if isinstance(v, dict):
        return tuple(sorted((str(k), _plain(x)) for k, x in v.items()))
    if isinstance(v, list):
        return tuple(_plain(x) for x in v)
    return v


def _kind(value) -> str:
    return {dict: "a mapping", list: "a list", LDict: "a mapping", LList: "a list"}.get(type(value), repr(value))


def _close(word: str, choices) -> str | None:
    import difflib

    hits = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.6)
    return hits[0] if hits else None


def resolve_suite_path(suite: str | Path) -> Path:
    """A suite name (``ci`` -> ``bench/suites/ci.yaml``) or a path to a YAML file."""
    p = Path(suite)
    if p.suffix in (".yaml", ".yml") or p.is_file():
        if not p.is_file():
            raise BadInput(f"suite file {p} does not exist")
        return p
    for ext in (".yaml", ".yml"):
        cand = SUITE_DIR / f"{suite}{ext}"
        if cand.is_file():
            return cand
    names = sorted(f.stem for f in SUITE_DIR.glob("*.y*ml"))
    raise BadInput(f"unknown suite {suite!r}; shipped suites: {', '.join(names) or 'none'}, or a path to a .yaml file")


def load_suite(suite: str | Path) -> Suite:
    """Read and validate a suite; every problem raises ``BadInput`` naming file and line."""
    path = resolve_suite_path(suite)
    doc = load_yaml(path)
    p = _Parser(path)
    top = p.mapping(doc, 1, "the suite", TOP_KEYS)
    name = p.name(top.get("name", path.stem), top.key_lines.get("name", 1), "name")
    if name in (".", "..") or Path(name).name != name or "\\" in name:
        raise p.err(top.key_lines.get("name", 1), f"name {name!r} must be a plain name, without / or .. "
                    f"(it names the folder runs/bench/NAME)")
    description = str(top.get("description", "") or "")
    require_all = top.get("require_all", False)
    if not isinstance(require_all, bool):
        raise p.err(top.key_lines["require_all"], f"require_all must be true or false, got {require_all!r}")
    base_eval = p.evaluation(top.get("evaluation"), top.key_lines.get("evaluation", 1), DEFAULT_EVAL)
    defined = p.define(top["define"], top.key_lines["define"]) if "define" in top else {}

    grid_keys_at_top = [k for k in ("controllers", "plants", "scenarios", "seeds") if k in top]
    if "grids" in top and grid_keys_at_top:
        raise p.err(top.key_lines[grid_keys_at_top[0]], f"{grid_keys_at_top[0]!r} at the top level and 'grids' "
                    "together: put every grid under 'grids'")
    if "grids" in top:
        grids = p.seq(top["grids"], top.key_lines["grids"], "grids")
        grid_lines = [p.item_line(grids, i, top.key_lines["grids"]) for i in range(len(grids))]
    elif grid_keys_at_top:
        grids, grid_lines = [top], [1]
    else:
        raise p.err(1, "the suite has no grid: give 'grids' (or controllers/plants/scenarios/seeds)")

    cells: list[Cell] = []
    seen = set()
    controllers: dict[str, tuple] = {}
    for gi, (grid, gl) in enumerate(zip(grids, grid_lines), start=1):
        keys = GRID_KEYS if grid is not top else TOP_KEYS
        g = p.mapping(grid, gl, f"grid {gi}" if grid is not top else "the suite", keys,
                      required=("controllers", "plants", "scenarios"))
        kl = g.key_lines
        ev_d = p.evaluation(g.get("evaluation"), kl.get("evaluation", gl), base_eval) if grid is not top else base_eval
        ev = EvalSettings(ev_d["seconds"], ev_d["warmup"], ev_d["model"])
        ctrls = p.controllers(g["controllers"], kl["controllers"], defined)
        plants = p.plants(g["plants"], kl["plants"])
        scenarios = p.scenarios(g["scenarios"], kl["scenarios"])
        seeds = p.seeds(g["seeds"], kl["seeds"]) if "seeds" in g else [0]
        if "seeds" in g and any(isinstance(x, tuple) for x in plants):
            raise p.err(kl["seeds"], "this grid has batched perturbed members, whose exciter seed is their member "
                        "seed (row r: member first + r, exciter seed first + r): drop 'seeds' here or put the "
                        "batched entries in a grid of their own")
        compare = None
        if "sim_vs_experiment" in g:
            compare = p.plant_name(g["sim_vs_experiment"], kl["sim_vs_experiment"], "sim_vs_experiment")
            if compare == "rig" or compare.startswith("perturbed:") and compare.count(":") == 1:
                raise p.err(kl["sim_vs_experiment"], f"sim_vs_experiment names the simulation plant compared with "
                            f"the rig: one model plant (fir, ode, ...), got {compare!r}")
            if plants != ["rig"]:
                raise p.err(kl["plants"], "a grid with sim_vs_experiment runs on the rig: give plants: [rig]")
            for spec, cl in ctrls:
                if spec.options:
                    raise p.err(cl, f"controller {spec.label!r}: sim_vs_experiment cells take no controller options "
                                "(bench.sim2real.sim_vs_experiment has none)")
        for spec, cl in ctrls:
            prev = controllers.get(spec.label)
            if prev and prev[0] != spec:
                raise p.err(cl, f"controller label {spec.label!r} means two different things in this suite")
            controllers.setdefault(spec.label, (spec, cl))
            for tseed in (spec.train_seeds or (None,)):
                for plant in plants:
                    plant, bspec = plant if isinstance(plant, tuple) else (plant, None)
                    for scen in scenarios:
                        for seed in ([int(plant.rsplit(":", 1)[1])] if bspec else seeds):
                            cell = Cell(spec, plant, scen, seed, ev, tseed, bspec, compare)
                            if cell not in seen:
                                seen.add(cell)
                                cells.append(cell)
                                if len(cells) > MAX_CELLS:
                                    raise p.err(gl, f"the suite has more than {MAX_CELLS:,} cells")

    unavailable = {}
    for label, (spec, cl) in controllers.items():
        reason = training_status() if spec.train else controller_status(spec.name)
        if reason:
            if require_all:
                raise p.err(cl, f"controller {label!r}: {reason} (the suite says require_all: true)")
            unavailable[label] = reason

    lb = LeaderboardSpec(title=f"avcbench leaderboard: suite {name}")
    if "leaderboard" in top:
        m = p.mapping(top["leaderboard"], top.key_lines["leaderboard"], "leaderboard", LEADERBOARD_KEYS)
        for k in ("page", "results", "figures", "title"):
            if k in m:
                setattr(lb, k, p.name(m[k], m.key_lines[k], f"leaderboard.{k}"))
        if "study" in m:
            if m["study"] not in STUDIES:
                raise p.err(m.key_lines["study"], f"unknown study {m['study']!r}; accepted: {', '.join(STUDIES)}")
            lb.study = m["study"]
        for k in ("page", "results", "figures"):
            v = getattr(lb, k)
            if Path(v).is_absolute() or ".." in Path(v).parts:
                raise p.err(m.key_lines[k], f"leaderboard.{k} must be a path inside the leaderboard folder, got {v!r}")
        if "psd" in m:
            items = p.seq(m["psd"], m.key_lines["psd"], "leaderboard.psd")
            for i, item in enumerate(items):
                il = p.item_line(items, i, m.key_lines["psd"])
                d = p.mapping(item, il, "a leaderboard.psd entry", PSD_KEYS, required=PSD_KEYS)
                pair = (str(d["plant"]), str(d["scenario"]))
                if not any(c.plant == pair[0] and c.scenario == pair[1] for c in cells):
                    raise p.err(il, f"leaderboard.psd: no cell of this suite runs plant {pair[0]!r} under {pair[1]!r}")
                lb.psd.append(pair)

    floors = []
    if "floors" in top:
        items = p.seq(top["floors"], top.key_lines["floors"], "floors")
        for i, item in enumerate(items):
            il = p.item_line(items, i, top.key_lines["floors"])
            d = p.mapping(item, il, "a floor", FLOOR_KEYS, required=FLOOR_KEYS)
            if d["controller"] not in controllers:
                raise p.err(d.key_lines["controller"], f"floor for controller {d['controller']!r}, which this suite does not run")
            if not any(c.plant == d["plant"] and c.scenario == d["scenario"] and c.label == d["controller"] for c in cells):
                raise p.err(il, f"floor for {d['controller']} on {d['plant']}/{d['scenario']}: no such cell in this suite")
            if d["metric"] not in FLOOR_METRICS:
                raise p.err(d.key_lines["metric"], f"unknown floor metric {d['metric']!r}; accepted: {', '.join(FLOOR_METRICS)}")
            lo = d["min"]
            if isinstance(lo, bool) or not isinstance(lo, (int, float)) or lo != lo or lo in (float("inf"), float("-inf")):
                raise p.err(d.key_lines["min"], f"floor min must be a finite number, got {lo!r}")
            floors.append(Floor(d["controller"], d["plant"], d["scenario"], d["metric"], float(lo), f"{path}:{il}"))

    return Suite(name, path, description, require_all, cells, [s for s, _ in controllers.values()], lb, floors,
                 unavailable)
