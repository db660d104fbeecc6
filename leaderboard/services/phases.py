"""How a ground-truth root maps to leaderboard phases.

``ROOT/<phase>/monaco4d.json``: every sub-directory holding a Monaco4D dataset root is a phase named
after the directory (``dev``, ``test``, ...). The phase named ``dev`` has public GT (the submission
viewer may show its frames); every other phase is hidden. A ROOT that is itself a dataset root
(``ROOT/monaco4d.json``) is served as the single hidden phase ``test``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from leaderboard.models import Phase
from monaco4d.errors import FormatError

PUBLIC_PHASES = frozenset({"dev"})
INDEX = "monaco4d.json"


@dataclass(frozen=True)
class PhaseSpec:
    name: str
    gt_root: Path
    public_gt: bool
    sequences: tuple[str, ...]


def discover_phases(root: str | Path) -> dict[str, PhaseSpec]:
    from monaco4d.schema import load_root_index

    root = Path(root)
    if not root.is_dir():
        raise FormatError(root, "ground-truth root is not a directory")
    if (root / INDEX).is_file():
        idx = load_root_index(root)
        return {"test": PhaseSpec("test", root, False, tuple(idx.sequences))}
    out: dict[str, PhaseSpec] = {}
    for sub in sorted(p for p in root.iterdir() if p.is_dir() and (p / INDEX).is_file()):
        idx = load_root_index(sub)
        out[sub.name] = PhaseSpec(sub.name, sub, sub.name in PUBLIC_PHASES, tuple(idx.sequences))
    if not out:
        raise FormatError(root, f"no phases: expected {INDEX} here or in sub-directories (dev/, test/)")
    return out


def sync_phases(session: Session, specs: dict[str, PhaseSpec]) -> None:
    """Create/update a Phase row per spec (phases are never deleted: their results stay published)."""
    for spec in specs.values():
        row = session.scalar(select(Phase).where(Phase.name == spec.name))
        if row is None:
            session.add(Phase(name=spec.name, public_gt=spec.public_gt, sequences=list(spec.sequences)))
        else:
            row.public_gt, row.sequences = spec.public_gt, list(spec.sequences)
