"""``tomgs batch LIST``: the recording list it reads and the summary file it writes.

Two list forms, told apart by the file name (``.yaml``/``.yml``) or, for any other name, by the
first entry starting with ``- `` (a YAML sequence):

Text, one recording per line; ``#`` starts a comment; fields split as a shell would (quote paths
with spaces); ``KEY=VALUE`` fields after the two paths are options (see below)::

    # INPUT              WORKSPACE         [OPTIONS]
    recordings/lab_01    ws/lab_01
    recordings/lab_02    ws/lab_02         ingest.resize=160x128 map.mapper.iters_per_keyframe=8
    "/data/corridor 3"   ws/corridor_3     mesh=true

YAML, a list of mappings with ``input``, ``workspace`` and optional ``options``::

    - input: recordings/lab_01
      workspace: ws/lab_01
    - input: recordings/lab_02
      workspace: ws/lab_02
      options:
        ingest: {resize: 160x128}
        map: {mapper.iters_per_keyframe: 8}     # or map: {mapper: {iters_per_keyframe: 8}}
        mesh: true

Relative ``input`` and ``workspace`` paths are resolved against the list file's folder (made
absolute). Options
are ``STAGE.FIELD=VALUE`` (a field of that stage's config, nested fields with dots, as ``tomgs
run`` builds them) or one of the pipeline-wide :data:`PIPELINE_KEYS`; a text value is read as a
YAML scalar (``8`` an int, ``true`` a bool, ``160x128`` a string). Which stages and fields exist is
checked by the batch runner, which knows the configs; this module checks the layout and reports
every bad line as ``LIST:LINE: what``.

Summary (``write_batch_summary``): JSON, one record per recording, rewritten atomically as
recordings finish; its first key carries tomgs's signature, so a later batch may replace it.
"""
from __future__ import annotations

import json
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML  # ships with rosbags
from ruamel.yaml.error import YAMLError

from tomgs_formats.outputs import SIGNATURE
from tomgs_formats.workspace import write_text_atomic
from tomgs_recon.errors import InputError

PIPELINE_KEYS = ("mesh", "depth_model")   # options of the whole pipeline (``tomgs run --mesh / --depth``)
YAML_SUFFIXES = (".yaml", ".yml")
SUMMARY_SUFFIX = ".summary.json"


def _yaml() -> YAML:
    return YAML(typ="safe", pure=True)   # the safe loader: plain data only, no tags that construct objects


@dataclass(frozen=True)
class BatchEntry:
    """One recording of a batch list."""

    input: Path
    """resolved against the list's folder"""
    workspace: Path
    """resolved against the list's folder"""
    options: dict[str, Any] = field(default_factory=dict)
    """{'mesh': bool, '<stage>': {'field.sub': value}}"""
    source: str = ""
    """'LIST:LINE', for messages"""


def default_summary_path(list_path: str | os.PathLike) -> Path:
    """Where ``tomgs batch LIST`` writes its summary unless told: ``<LIST without suffix>.summary.json``
    beside the list (``runs/batch.txt`` -> ``runs/batch.summary.json``)."""
    p = Path(list_path)
    return p.with_name(p.stem + SUMMARY_SUFFIX)


def parse_value(text: str) -> Any:
    """A text option value as a YAML scalar (int, float, bool, null or string)."""
    try:
        v = _yaml().load(text)
    except (YAMLError, RecursionError):
        return text
    return v if v is None or isinstance(v, (bool, int, float, str)) else text


def parse_option(token: str, where: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value); ``InputError`` naming ``where`` when it has no ``=`` or key."""
    key, sep, value = token.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise InputError(f"{where}: {token!r}: expected an option KEY=VALUE (e.g. ingest.resize=160x128)")
    return key, parse_value(value.strip())


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def normalise_options(raw: Any, where: str) -> dict[str, Any]:
    """Options as ``{pipeline key: value, stage: {"field.sub": value}}`` from either a nested
    mapping (YAML) or a flat one with dotted keys (text lines, ``-o`` options)."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise InputError(f"{where}: options must be a mapping (stage: {{field: value}}), got {type(raw).__name__}")
    out: dict[str, Any] = {}
    for key, value in raw.items():
        key = str(key)
        head, _, rest = key.partition(".")
        if head in PIPELINE_KEYS:
            if rest or isinstance(value, dict):
                raise InputError(f"{where}: option {key!r}: {head} takes one value")
            out[head] = value
            continue
        flat: dict[str, Any] = {}
        if rest:
            _flatten(rest, value, flat)
        elif isinstance(value, dict) and value:
            _flatten("", value, flat)
        else:
            raise InputError(f"{where}: option {key!r}: expected STAGE.FIELD=VALUE or one of "
                             f"{', '.join(PIPELINE_KEYS)}")
        out.setdefault(head, {}).update(flat)
    return out


def merge_options(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` on top (both normalised); stage mappings merge field by field."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = dict(v) if isinstance(v, dict) else v
    return out


def _base(list_path: Path) -> Path:
    """The folder relative entries start from, absolute: the tasks may run in another current
    folder (Ray workers, cluster nodes)."""
    return Path(os.path.abspath(list_path.parent))


def _resolve(base: Path, text: Any, what: str, where: str) -> Path:
    if not isinstance(text, (str, os.PathLike)) or not str(text).strip():
        raise InputError(f"{where}: {what} must be a path, got {text!r}")
    p = Path(os.path.expanduser(str(text).strip()))
    return p if p.is_absolute() else base / p


def _is_yaml(path: Path, text: str) -> bool:
    if path.suffix.lower() in YAML_SUFFIXES:
        return True
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            return s == "-" or s.startswith("- ")
    return False


def _read_text_list(path: Path, text: str) -> list[BatchEntry]:
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        where = f"{path}:{n}"
        try:
            fields = shlex.split(line, comments=True)
        except ValueError as e:
            raise InputError(f"{where}: {e} in {line.strip()!r}") from None
        if not fields:
            continue
        if len(fields) < 2:
            raise InputError(f"{where}: expected `INPUT WORKSPACE [KEY=VALUE ...]`, got {line.strip()!r}")
        opts = dict(parse_option(f, where) for f in fields[2:])
        out.append(BatchEntry(_resolve(_base(path), fields[0], "INPUT", where),
                              _resolve(_base(path), fields[1], "WORKSPACE", where),
                              normalise_options(opts, where), where))
    return out


def _read_yaml_list(path: Path, text: str) -> list[BatchEntry]:
    try:
        root = _yaml().compose(text)
        data = _yaml().load(text)
    except RecursionError:
        raise InputError(f"{path}: YAML nested too deeply to be a batch list") from None
    except YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise InputError(f"{path}{line}: not valid YAML ({problem})") from None
    if data is None:
        return []
    if not isinstance(data, list):
        raise InputError(f"{path}:1: expected a YAML list of {{input, workspace, options}} entries")
    out = []
    for node, item in zip(root.value, data):
        where = f"{path}:{node.start_mark.line + 1}"
        if not isinstance(item, dict):
            raise InputError(f"{where}: expected a mapping with input and workspace, got {item!r}")
        unknown = sorted(set(map(str, item)) - {"input", "workspace", "options"})
        if unknown:
            raise InputError(f"{where}: unknown key(s) {unknown} (expected input, workspace, options)")
        for key in ("input", "workspace"):
            if key not in item:
                raise InputError(f"{where}: missing {key}")
        out.append(BatchEntry(_resolve(_base(path), item["input"], "input", where),
                              _resolve(_base(path), item["workspace"], "workspace", where),
                              normalise_options(item.get("options"), where), where))
    return out


def read_batch_list(path: str | os.PathLike) -> list[BatchEntry]:
    """The recordings of list file ``path`` (text or YAML, see the module docstring), in order.

    ``InputError`` (``LIST:LINE: what``) on a malformed line, an empty list, or two entries that
    share a workspace (two writers of one workspace would only wait on each other's lock).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: batch list not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: unreadable batch list ({e})") from None
    entries = _read_yaml_list(path, text) if _is_yaml(path, text) else _read_text_list(path, text)
    if not entries:
        raise InputError(f"{path}: no recordings listed")
    seen: dict[Path, str] = {}
    for e in entries:
        key = Path(os.path.abspath(e.workspace))
        if key in seen:
            raise InputError(f"{e.source}: workspace {e.workspace} is also the workspace of {seen[key]}")
        seen[key] = e.source
    return entries


def write_batch_summary(path: str | os.PathLike, doc: dict) -> None:
    """Write the summary ``doc`` (atomically) with tomgs's signature as its first key."""
    body = {"written_by": SIGNATURE.decode() + " batch"}
    body.update(doc)
    write_text_atomic(path, json.dumps(body, indent=1, default=str) + "\n")


def read_batch_summary(path: str | os.PathLike) -> dict:
    """A summary :func:`write_batch_summary` wrote (``InputError`` when unreadable)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: unreadable batch summary ({e})") from None
    if not isinstance(d, dict) or "recordings" not in d:
        raise InputError(f"{p}: not a tomgs batch summary")
    return d
