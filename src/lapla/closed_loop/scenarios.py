"""The closed-loop scenario set: a versioned YAML file, validated here, so that results are
comparable across runs.

A scenario is one MetaDrive episode: a procedural map (``map``: a block string such as ``"XC"``,
MetaDrive's letters: S straight, C curve, X intersection, T T-junction, O roundabout, r/R on/off
ramp, y/Y merge/split; or a block count), the map seed (which also seeds MetaDrive's traffic),
the traffic density, the duration and the planner session's random seed. The IDM expert drives
the first ``warmup_s`` seconds of every scenario (the planner server needs camera frames at t and
t - 0.5 s and 2 s of egomotion before it can plan; AlpaSim likewise starts its rollouts on the
logged trajectory), then the driver under test takes over.

``route_m`` is the route a scenario asks for: the distance along MetaDrive's navigation route
that the IDM expert covers from the end of the warm-up to the end of the scenario, measured when
the file was generated (route completion is progress over ``route_m``, capped at 100 %). The
generator (``python -m lapla.closed_loop.scenarios --write FILE``) drives the expert over seeded
candidates and keeps those in which the expert has no at-fault collision, stays on the road and
covers at least ``MIN_ROUTE_M``: like AlpaSim's logged scenes, every scenario is one a competent
driver completes. Changing the set means a new file with a new ``version``.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
from pathlib import Path
from typing import Annotated

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from lapla.data.sources.metadrive import MAP_POOL  # the generator's map mix (extract's scenario_pool too)

BLOCKS = "SCXTOrRyY"  # the MetaDrive block letters the generator and the validator accept
MIN_ROUTE_M = 40.0

DENSITIES = (0.1, 0.15, 0.2, 0.3)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Scenario(_Model):
    id: str = Field(pattern=r"^[a-z0-9_]+$")
    map: Annotated[int, Field(ge=1, le=12)] | str
    map_seed: int = Field(ge=0)
    traffic_density: float = Field(ge=0, le=1)
    duration_s: float = Field(ge=3, le=300)
    seed: int = Field(0, ge=0)
    route_m: float = Field(gt=0)

    @field_validator("map")
    @classmethod
    def _blocks(cls, value):
        if isinstance(value, str) and not re.fullmatch(f"[{BLOCKS}]{{1,12}}", value):
            raise ValueError(f"map {value!r}: a block string of 1-12 letters from {BLOCKS!r} or a block count")
        return value


class ScenarioSet(_Model):
    version: int = Field(ge=1)
    name: str = Field(min_length=1)
    simulator: str  # the simulator build route_m was measured with
    warmup_s: float = Field(ge=0.5, le=30)
    scenarios: list[Scenario] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self):
        ids = [s.id for s in self.scenarios]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"scenario ids must be unique, repeated: {dup}")
        short = [s.id for s in self.scenarios if s.duration_s <= self.warmup_s + 1]
        if short:
            raise ValueError(f"scenarios {short} are not longer than warmup_s + 1 s")
        return self

    def shard(self, index: int, count: int) -> list[Scenario]:
        """Round-robin shard ``index`` of ``count`` (so every shard mixes the map kinds)."""
        if not 0 <= index < count:
            raise ValueError(f"shard {index} is not in [0, {count})")
        return self.scenarios[index::count]

    def by_id(self) -> dict[str, Scenario]:
        return {s.id: s for s in self.scenarios}


class ScenarioError(ValueError):
    """The scenario file is missing or invalid; the message names the file and the problem."""


def load(path: str | Path) -> ScenarioSet:
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: scenario file does not exist")
    try:
        raw = yaml.safe_load(path.read_text())
        return ScenarioSet.model_validate(raw)
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML: {e}") from None
    except ValidationError as e:
        lines = [f"{'.'.join(str(p) for p in err['loc']) or '(file)'}: {err['msg']}" for err in e.errors()]
        raise ScenarioError(f"{path}: invalid scenario file:\n  " + "\n  ".join(lines)) from None


def file_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def generate(count: int, start_seed: int, duration_s: float, warmup_s: float, log=print) -> list[dict]:
    """Drive the IDM expert over seeded candidates (map kinds in turn, seeded densities) and keep the
    first ``count`` it completes cleanly; ``route_m`` is the expert's progress after the warm-up."""
    import numpy as np

    from lapla.closed_loop.runtime import RuntimeSettings, run_scenario

    settings = RuntimeSettings(warmup_s=warmup_s)
    rng = np.random.default_rng(start_seed)
    kept, candidate = [], 0
    while len(kept) < count:
        i = len(kept)
        seed = start_seed + candidate
        trial = Scenario(
            id=f"cl_{i:03d}",
            map=MAP_POOL[candidate % len(MAP_POOL)],
            map_seed=seed,
            traffic_density=float(rng.choice(DENSITIES)),
            duration_s=duration_s,
            seed=i,
            route_m=1e9,
        )
        candidate += 1
        row = run_scenario(trial, settings).summary
        ok = not row["fault_collision"] and not row["offroad"] and row["progress_m"] >= MIN_ROUTE_M
        log(
            f"candidate {candidate}: map {trial.map} seed {seed} -> progress {row['progress_m']:.1f} m, "
            f"fc {row['fault_collision']}, or {row['offroad']}: {'kept' if ok else 'dropped'}"
        )
        if ok:
            kept.append(trial.model_copy(update={"route_m": float(int(row["progress_m"]))}).model_dump())
    return kept


def main(argv=None) -> int:
    from importlib.metadata import version

    ap = argparse.ArgumentParser(description="generate the closed-loop scenario file")
    ap.add_argument("--write", required=True, help="output YAML path")
    ap.add_argument("--count", type=int, default=60)
    ap.add_argument("--start-seed", type=int, default=5000)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--version", type=int, default=1)
    args = ap.parse_args(argv)
    scenarios = generate(args.count, args.start_seed, args.duration, args.warmup)
    name = Path(args.write).stem
    doc = {
        "version": args.version,
        "name": name,
        "simulator": f"metadrive-simulator {version('metadrive-simulator')}",
        "warmup_s": args.warmup,
        "scenarios": scenarios,
    }
    header = (
        f"# The closed-loop scenario set {name} (see lapla.closed_loop.scenarios). Generated by\n"
        f"#   python -m lapla.closed_loop.scenarios --write {args.write} --count {args.count} "
        f"--start-seed {args.start_seed} --duration {args.duration} --warmup {args.warmup}\n"
        "# route_m: the IDM expert's progress along the route after the warm-up. Do not edit in place:\n"
        "# a changed set is a new file with a new version.\n"
    )
    body = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)
    Path(args.write).parent.mkdir(parents=True, exist_ok=True)
    Path(args.write).write_text(header + body)
    ScenarioSet.model_validate(yaml.safe_load(Path(args.write).read_text()))
    print(f"wrote {len(scenarios)} scenarios to {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
