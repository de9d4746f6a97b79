"""Every field of physdepth.config.Config is read somewhere in the package: a config value that
nothing reads (data.flip once was one) would be a setting that silently does nothing.

A read is an attribute load `X.field` in the code of physdepth/ (not config.py itself, not in a
comment or string, not a method call `x.flip(...)`, not an assignment target) whose receiver X
is a config object: a name `cfg` / `config` / `*_cfg`, a section (`….model`, `….loss`, `….data`,
`….train`) or the sections' local aliases `m`, `d`, `t` (`d, t = cfg.data, cfg.train`); or
`getattr(X, "field"…)` with such an X.
"""
import ast
import dataclasses
from pathlib import Path

import pytest

import physdepth
from physdepth.config import Config

PACKAGE = Path(physdepth.__file__).parent
SECTIONS = tuple(f.name for f in dataclasses.fields(Config))
ALIASES = {"cfg", "config", "m", "d", "t", *SECTIONS}


def _receiver(node: ast.expr) -> str | None:
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Name):
        return node.id
    return None


def _is_config(name: str | None) -> bool:
    return name is not None and (name in ALIASES or name.endswith("_cfg"))


def config_reads(source: str) -> set[str]:
    """Attribute names read from config-like receivers in one module's source."""
    tree = ast.parse(source)
    called = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    reads = set()
    for n in ast.walk(tree):
        if (isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Load) and id(n) not in called
                and _is_config(_receiver(n.value))):
            reads.add(n.attr)
        elif (isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "getattr"
              and len(n.args) >= 2 and isinstance(n.args[1], ast.Constant)
              and isinstance(n.args[1].value, str) and _is_config(_receiver(n.args[0]))):
            reads.add(n.args[1].value)
    return reads


def _all_reads() -> set[str]:
    reads: set[str] = set()
    for path in PACKAGE.rglob("*.py"):
        if path != PACKAGE / "config.py":
            reads |= config_reads(path.read_text())
    return reads


FIELDS = [(s, f.name) for s in SECTIONS for f in dataclasses.fields(getattr(Config(), s))]


def test_the_scan_sees_reads_and_ignores_what_is_not_one():
    src = '''
d, t = cfg.data, cfg.train
a = d.height + t.lr + self.cfg.loss.g + getattr(cfg.model, "init_depth", None)
b = image.flip(-1)                 # a method call, not data.flip
cfg.model.use_ppm = True           # a write
c = other.batch_size               # not a config receiver
"cfg.data.spec"                    # a string
'''
    assert config_reads(src) == {"data", "train", "loss", "model", "height", "lr", "g", "init_depth"}


@pytest.mark.parametrize("section, name", FIELDS, ids=[f"{s}.{n}" for s, n in FIELDS])
def test_every_config_field_is_read(section, name):
    assert name in READS, (f"{section}.{name} is a config field that nothing in physdepth/ reads: "
                           "use it or remove it")


READS = _all_reads()
