"""The trajectory dataset: one row per environment step, as a ``datasets.Dataset``.

This is the record that flows between every stage of RICOL (rollout -> reflector -> scorer ->
advantages -> trainer); it can be saved with ``save_to_disk`` / ``to_parquet``, reloaded, and
shared with ``push_to_hub``. :data:`FEATURES` is the schema, :func:`validate_trajectories` checks
a dataset against it with messages that name the offending column.

Columns (schema version :data:`SCHEMA_VERSION`):

=================  =============  ==========================================================
column             type           meaning
=================  =============  ==========================================================
schema_version     int32          version of this schema the row was written with
episode_id         string         unique id of the episode (rows of an episode share it)
env_id             string         environment id, e.g. ``"babyai/goto"``
seed               int64          the episode's reset seed (-1: none)
step               int32          step index t within the episode, from 0
mission            string         the episode's goal text
observation        string         observation text at step t (the state the action was taken in)
next_observation   string         observation text after the action
prompt             list of        the chat messages the policy saw: ``{"role", "content"}``
                   messages
actions            list[string]   the action set (empty for free-text games)
action             string         the policy's output text
action_index       int32          index of the action in ``actions`` (-1: matched none)
action_played      string         the action the environment executed (fallback if invalid)
valid_action       bool           whether ``action`` named a valid action
action_logprobs    list[float32]  log pi(a|x) over ``actions``, renormalised (empty: free text)
reward             float32        reward r_t received after the action
return_to_go       float32        sum_{t'>=t} gamma^(t'-t) r_t'
terminated         bool           the episode ended at this step by the game's rules
truncated          bool           the episode was cut at this step (step limit)
episode_success    bool           whether the episode (all its rows) ended in success
env_state          string         JSON snapshot of the true state at step t (``info["state"]``),
                                  for scripted hindsight reflectors; ``""`` when unavailable
=================  =============  ==========================================================
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable, Sequence

import datasets

__all__ = [
    "SCHEMA_VERSION",
    "FEATURES",
    "TrajectorySchemaError",
    "validate_trajectories",
    "summarize",
    "success_interval",
    "seed_interval",
    "paired_seed_difference",
    "replace_columns",
    "episodes",
    "load_trajectories",
]

SCHEMA_VERSION = 1

FEATURES = datasets.Features(
    {
        "schema_version": datasets.Value("int32"),
        "episode_id": datasets.Value("string"),
        "env_id": datasets.Value("string"),
        "seed": datasets.Value("int64"),
        "step": datasets.Value("int32"),
        "mission": datasets.Value("string"),
        "observation": datasets.Value("string"),
        "next_observation": datasets.Value("string"),
        "prompt": datasets.List({"role": datasets.Value("string"), "content": datasets.Value("string")}),
        "actions": datasets.List(datasets.Value("string")),
        "action": datasets.Value("string"),
        "action_index": datasets.Value("int32"),
        "action_played": datasets.Value("string"),
        "valid_action": datasets.Value("bool"),
        "action_logprobs": datasets.List(datasets.Value("float32")),
        "reward": datasets.Value("float32"),
        "return_to_go": datasets.Value("float32"),
        "terminated": datasets.Value("bool"),
        "truncated": datasets.Value("bool"),
        "episode_success": datasets.Value("bool"),
        "env_state": datasets.Value("string"),
    }
)


class TrajectorySchemaError(ValueError):
    """A dataset does not follow the trajectory schema (the message says which column and why)."""


def _type_name(feature: Any) -> str:
    if isinstance(feature, datasets.Value):
        return feature.dtype
    if isinstance(feature, datasets.List):
        return f"list[{_type_name(feature.feature)}]"
    if isinstance(feature, dict):
        return "{" + ", ".join(f"{k}: {_type_name(v)}" for k, v in feature.items()) + "}"
    return type(feature).__name__


_COMPATIBLE = {
    "int32": {"int8", "int16", "int32", "int64"},
    "int64": {"int8", "int16", "int32", "int64"},
    "float32": {"float16", "float32", "float64"},
    "bool": {"bool"},
    "string": {"string", "large_string"},
}


def _compatible(expected: Any, actual: Any) -> bool:
    if isinstance(expected, datasets.Value):
        return isinstance(actual, datasets.Value) and actual.dtype in _COMPATIBLE.get(expected.dtype, {expected.dtype})
    if isinstance(expected, datasets.List):
        inner = getattr(actual, "feature", None)
        if isinstance(actual, (datasets.List, datasets.LargeList)) or type(actual).__name__ == "Sequence":
            return _compatible(expected.feature, inner)
        if isinstance(actual, list) and len(actual) == 1:  # older datasets spell lists as [feature]
            return _compatible(expected.feature, actual[0])
        return False
    if isinstance(expected, dict):
        return isinstance(actual, dict) and all(k in actual and _compatible(v, actual[k]) for k, v in expected.items())
    return expected == actual


def validate_trajectories(dataset: datasets.Dataset, required: Iterable[str] | None = None) -> None:
    """Check ``dataset`` against :data:`FEATURES`; raise :class:`TrajectorySchemaError` if not.

    Checks that every column is present (or just ``required`` ones) with a compatible type,
    that ``schema_version`` is not newer than this library's, and that steps of each episode are
    numbered 0, 1, ... without gaps. Extra columns (e.g. feedback added by later stages) are
    allowed.
    """
    if not isinstance(dataset, datasets.Dataset):
        raise TrajectorySchemaError(f"expected a datasets.Dataset, got {type(dataset).__name__}")
    names = list(required) if required is not None else list(FEATURES)
    missing = [name for name in names if name not in dataset.column_names]
    if missing:
        raise TrajectorySchemaError(
            f"trajectory dataset is missing column(s) {missing}; expected the columns of "
            f"ricol_trl.trajectories.FEATURES (schema version {SCHEMA_VERSION})"
        )
    for name in names:
        expected, actual = FEATURES[name], dataset.features[name]
        if not _compatible(expected, actual):
            raise TrajectorySchemaError(
                f"column {name!r} has type {_type_name(actual)}, expected {_type_name(expected)}"
            )
    if len(dataset) == 0:
        return
    if "schema_version" in names:
        newest = max(dataset["schema_version"])
        if newest > SCHEMA_VERSION:
            raise TrajectorySchemaError(
                f"dataset has schema_version {newest}, newer than this library's {SCHEMA_VERSION}; "
                "upgrade ricol-trl to read it"
            )
    if "episode_id" in names and "step" in names:
        steps: dict[str, list[int]] = {}
        for episode, step in zip(dataset["episode_id"], dataset["step"]):
            steps.setdefault(episode, []).append(step)
        for episode, numbers in steps.items():
            if sorted(numbers) != list(range(len(numbers))):
                raise TrajectorySchemaError(
                    f"episode {episode!r} has steps {sorted(numbers)[:10]}...; expected 0..{len(numbers) - 1}"
                )


def episodes(dataset: datasets.Dataset) -> dict[str, list[int]]:
    """Row indices of each episode, in step order: ``{episode_id: [row, ...]}``."""
    groups: dict[str, list[tuple[int, int]]] = {}
    for row, (episode, step) in enumerate(zip(dataset["episode_id"], dataset["step"])):
        groups.setdefault(episode, []).append((step, row))
    return {episode: [row for _, row in sorted(pairs)] for episode, pairs in groups.items()}


def summarize(dataset: datasets.Dataset) -> dict[str, float]:
    """Episode-level summary: episodes, success_rate, mean_return, mean_length, invalid_action_rate."""
    groups = episodes(dataset)
    if not groups:
        return {"episodes": 0, "success_rate": 0.0, "mean_return": 0.0, "mean_length": 0.0, "invalid_action_rate": 0.0}
    rewards = dataset["reward"]
    success = dataset["episode_success"]
    valid = dataset["valid_action"]
    returns = [sum(rewards[r] for r in rows) for rows in groups.values()]
    return {
        "episodes": len(groups),
        "success_rate": sum(success[rows[0]] for rows in groups.values()) / len(groups),
        "mean_return": sum(returns) / len(groups),
        "mean_length": sum(len(rows) for rows in groups.values()) / len(groups),
        "invalid_action_rate": 1.0 - sum(valid) / len(valid),
    }


def replace_columns(dataset: datasets.Dataset, columns: dict[str, Any]) -> datasets.Dataset:
    """``dataset`` with each of ``columns`` (name -> one value per row) added, replacing a column
    of that name if it has one (a trajectory scored before, as in a saved iteration, can be
    scored again)."""
    for name, values in columns.items():
        if name in dataset.column_names:
            dataset = dataset.remove_columns(name)
        dataset = dataset.add_column(name, list(values))
    return dataset


def success_interval(rate: float, episodes: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 % for ``z=1.96``) of a success rate over ``episodes``
    independent episodes: ``(low, high)``. Unlike rate ± z s.e. it stays inside [0, 1] and is
    not empty at 0 % or 100 %."""
    if episodes <= 0:
        return 0.0, 1.0
    n, p = float(episodes), float(rate)
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


# Two-sided 95 % quantiles of Student's t with 1..30 degrees of freedom (standard tables).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def _t_interval(values: Sequence[float]) -> tuple[float, float]:
    """``(mean, half-width)`` of the 95 % Student-t interval of ``values`` (two or more)."""
    n = len(values)
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    df = n - 1
    t = _T975[df - 1] if df <= len(_T975) else 1.96 + (1.96 ** 3 + 1.96) / (4 * df)
    return mean, t * sd / math.sqrt(n)


def seed_interval(rates: Sequence[float]) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of per-seed success rates and its 95 % Student-t interval
    over seeds, clipped to [0, 1].

    The unit is the training seed: seeds evaluated on the same episodes are not independent
    episodes, so pooling S seeds of N episodes into one Wilson interval of S*N episodes
    understates the spread between training runs. Needs at least two seeds (one seed has no
    spread: ``ValueError``). Beyond 30 seeds the normal quantile with a first-order t
    correction is used.
    """
    values = [float(r) for r in rates]
    if len(values) < 2:
        raise ValueError(f"seed_interval needs at least two seeds' rates, got {len(values)}")
    if any(not 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"rates must lie in [0, 1], got {values}")
    mean, half = _t_interval(values)
    return mean, max(0.0, mean - half), min(1.0, mean + half)


def paired_seed_difference(rates: Sequence[float], baseline: Sequence[float]) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean over training seeds of ``rates[s] - baseline[s]`` -- two
    conditions trained with the same seeds and evaluated on the same episodes -- and its 95 %
    Student-t interval, in [-1, 1]. Pairing by seed removes the spread the seeds share (a seed
    that fails in both conditions), so it separates two conditions that the two
    :func:`seed_interval` s side by side cannot. Needs two or more pairs of rates in [0, 1]."""
    a, b = [float(r) for r in rates], [float(r) for r in baseline]
    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f"paired_seed_difference needs two or more pairs of rates, got {len(a)} and {len(b)}")
    if any(not 0.0 <= v <= 1.0 for v in a + b):
        raise ValueError(f"rates must lie in [0, 1], got {a} and {b}")
    mean, half = _t_interval([x - y for x, y in zip(a, b)])
    return mean, max(-1.0, mean - half), min(1.0, mean + half)


def load_trajectories(path_or_id: str, split: str = "train", **kwargs: Any) -> datasets.Dataset:
    """Load and validate a trajectory dataset from ``save_to_disk`` output, a parquet/JSON file,
    or a Hub id (where the network allows)."""
    import os

    if os.path.isdir(path_or_id) and os.path.exists(os.path.join(path_or_id, "dataset_info.json")):
        dataset = datasets.load_from_disk(path_or_id)
    elif path_or_id.endswith(".parquet"):
        dataset = datasets.Dataset.from_parquet(path_or_id)
    elif path_or_id.endswith((".json", ".jsonl")):
        dataset = datasets.Dataset.from_json(path_or_id)
    else:
        dataset = datasets.load_dataset(path_or_id, split=split, **kwargs)
    if isinstance(dataset, datasets.DatasetDict):
        dataset = dataset[split]
    validate_trajectories(dataset)
    return dataset


def state_json(state: Any) -> str:
    """Serialise an ``info["state"]`` snapshot for the ``env_state`` column."""
    if state is None:
        return ""
    return json.dumps(state, separators=(",", ":"), default=_json_default)


def _json_default(value: Any):
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"env state value of type {type(value).__name__} is not JSON-serialisable")
