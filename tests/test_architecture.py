"""The room table of docs/ARCHITECTURE.md, checked on the code's imports (module level and inside
functions alike): cores never import formats, rich, typer, the CLI or the stage runners; stage
runners import no UI library and read/write no file by hand (formats does); the CLI never imports a
core; formats imports only the few tomgs_recon modules the table allows."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORES = ("enhance", "depth", "geometry", "tracking", "mapping", "evaluation", "mesh", "simulate")
UI = ("rich", "typer")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _bad(imports: set[str], forbidden) -> list[str]:
    return sorted(m for m in imports if any(m == f or m.startswith(f + ".") for f in forbidden))


@pytest.mark.parametrize("core", CORES)
def test_cores_import_no_files_ui_or_stages(core):
    forbidden = ("tomgs_formats", "tomgs_cli", "tomgs_recon.stages") + UI
    bad = {str(p.relative_to(ROOT)): _bad(_imports(p), forbidden) for p in _files(f"tomgs_recon/{core}")}
    assert not {k: v for k, v in bad.items() if v}


def test_stage_runners_draw_and_print_nothing():
    """Runners report progress and warnings through stages/progress.py callbacks; the CLI renders them."""
    bad = {str(p.relative_to(ROOT)): _bad(_imports(p), UI) for p in _files("tomgs_recon/stages")}
    assert not {k: v for k, v in bad.items() if v}
    calls = {str(p.relative_to(ROOT)): [n.lineno for n in ast.walk(ast.parse(p.read_text()))
                                        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                                        and n.func.id == "print"] for p in _files("tomgs_recon/stages")}
    assert not {k: v for k, v in calls.items() if v}


def test_cli_imports_no_core():
    forbidden = tuple(f"tomgs_recon.{c}" for c in CORES)
    bad = {str(p.relative_to(ROOT)): _bad(_imports(p), forbidden) for p in _files("cli")}
    assert not {k: v for k, v in bad.items() if v}


def test_formats_imports_only_the_allowed_parts_of_tomgs_recon():
    allowed = {"tomgs_recon", "tomgs_recon.__version__", "tomgs_recon.errors", "tomgs_recon.geometry.camera"}
    for p in _files("formats"):
        ours = {m for m in _imports(p) if m.startswith("tomgs_recon") or m.startswith("tomgs_cli")}
        extra = {m for m in ours if m not in allowed and not any(m.startswith(a + ".") for a in allowed - {"tomgs_recon"})}
        assert not extra, f"{p.relative_to(ROOT)} imports {sorted(extra)}"
        assert not _bad(_imports(p), UI), f"{p.relative_to(ROOT)} imports a UI library"


def test_checker_sees_function_level_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from tomgs_formats.images import read_image\n    import rich.progress\n")
    assert _bad(_imports(f), ("tomgs_formats", "rich")) == ["rich.progress", "tomgs_formats.images",
                                                             "tomgs_formats.images.read_image"]


FILE_CALLS = {("json", "load"), ("json", "loads"), ("json", "dump"), ("np", "load"), ("np", "save"),
              ("np", "savez"), ("numpy", "load"), ("cv2", "imread"), ("cv2", "imwrite")}
FILE_METHODS = {"read_text", "write_text", "read_bytes", "write_bytes"}


def _file_io(path: Path) -> list[str]:
    """Calls that read or write a file by hand: json/np loads, Path.read_text/write_text, open()."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and (f.value.id, f.attr) in FILE_CALLS:
            out.append(f"{f.value.id}.{f.attr}:{node.lineno}")
        elif isinstance(f, ast.Attribute) and f.attr in FILE_METHODS:
            out.append(f"{f.attr}:{node.lineno}")
        elif isinstance(f, ast.Name) and f.id == "open":
            out.append(f"open:{node.lineno}")
    return out


@pytest.mark.parametrize("folder", ["tomgs_recon/stages", "cli"])
def test_artifacts_are_read_and_written_only_through_formats(folder):
    bad = {str(p.relative_to(ROOT)): _file_io(p) for p in _files(folder)}
    assert not {k: v for k, v in bad.items() if v}


# pycolmap's pipeline reads files, so SfM passes the frames through a private temporary folder
# (docs/ARCHITECTURE.md, "SfM and self-calibration": the one exception)
CORE_FILE_IO_EXCEPTIONS = {"tomgs_recon/tracking/sfm.py"}


@pytest.mark.parametrize("core", CORES)
def test_cores_read_and_write_no_files(core):
    bad = {str(p.relative_to(ROOT)): _file_io(p) for p in _files(f"tomgs_recon/{core}")}
    assert not {k: v for k, v in bad.items() if v and k not in CORE_FILE_IO_EXCEPTIONS}


def test_file_io_checker_sees_hand_written_reads(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import json\ndef g(p):\n    d = json.loads(p.read_text())\n    open(p)\n")
    assert sorted(_file_io(f)) == ["json.loads:3", "open:4", "read_text:3"]
