"""Config fields are documented the way nerfstudio's configs are: one attribute docstring under
each field (shown by IDEs and ``help()``), never a trailing comment; every field of a ``*Config``
or ``*Options`` dataclass has one."""
from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("tomgs_recon", "formats", "cli")


def _dataclasses(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for d in node.decorator_list:
                f = d.func if isinstance(d, ast.Call) else d
                if (f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")) == "dataclass":
                    yield node
                    break


def _problems(path: Path) -> list[str]:
    src = path.read_text()
    tree = ast.parse(src)
    trailing = {t.start[0] for t in tokenize.generate_tokens(io.StringIO(src).readline)
                if t.type == tokenize.COMMENT and src.split("\n")[t.start[0] - 1][:t.start[1]].strip()}
    out = []
    for cls in _dataclasses(tree):
        is_config = cls.name.endswith(("Config", "Options"))
        for k, st in enumerate(cls.body):
            if not isinstance(st, ast.AnnAssign):
                continue
            name = f"{path.relative_to(ROOT)}:{st.lineno} {cls.name}.{ast.unparse(st.target)}"
            if st.end_lineno in trailing:
                out.append(f"{name}: trailing comment instead of a docstring")
            nxt = cls.body[k + 1] if k + 1 < len(cls.body) else None
            documented = isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant) \
                and isinstance(nxt.value.value, str)
            if is_config and not documented:
                out.append(f"{name}: no docstring")
    return out


def test_config_fields_have_attribute_docstrings():
    problems = [p for folder in FOLDERS for f in sorted((ROOT / folder).rglob("*.py")) for p in _problems(f)]
    assert not problems, "\n".join(problems[:40]) + (f"\n... {len(problems)} in all" if len(problems) > 40 else "")
