"""The example campaign specs shipped as package data (``gimbal_mc.examples``).

The repository keeps them in ``examples/`` at the top (the README's first command runs one
from there); the wheel installs the same files into the package, so the web form and
``gimbal-mc examples`` find them wherever the server or the command runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

PACKAGE = "gimbal_mc.examples"
SUFFIXES = (".toml",)


@dataclass(frozen=True)
class Example:
    file: str  # e.g. "dispersion-25pct.toml"
    text: str  # the file's UTF-8 text


def shipped_examples() -> list[Example]:
    """Every shipped example spec, sorted by file name."""
    root = resources.files(PACKAGE)
    found = [Example(entry.name, entry.read_text(encoding="utf-8"))
             for entry in root.iterdir() if entry.is_file() and entry.name.endswith(SUFFIXES)]
    return sorted(found, key=lambda e: e.file)


def copy_examples(folder: Path | str, *, overwrite: bool = False) -> list[Path]:
    """Write the shipped examples into ``folder`` (created if missing). An existing file of
    the same name is kept unless ``overwrite``: raises FileExistsError naming it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    examples = shipped_examples()
    if not overwrite:
        clash = [folder / e.file for e in examples if (folder / e.file).exists()]
        if clash:
            raise FileExistsError(f"{clash[0]} exists (use --force to overwrite)")
    written = []
    for e in examples:
        path = folder / e.file
        path.write_text(e.text, encoding="utf-8")
        written.append(path)
    return written
