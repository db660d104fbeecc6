"""Synthetic Monaco4D generator: procedural F1 sequences with exact ground truth.

``generate(out, preset="tiny", ...)`` writes a complete format-v1 dataset root; see
docs/synth.md. Submodules: track (section splines, speed profiles), scenery (static meshes), car
(procedural car + animation), rigs (camera rigs), lighting, textures, raycast (Embree renderer),
writer (per-camera rendering and file output), generator (orchestration).
"""

from __future__ import annotations

from typing import Any

GENERATOR_VERSION = "1.0.0"


def generate(*args: Any, **kwargs: Any):
    """See :func:`monaco4d.synth.generator.generate`."""
    from monaco4d.synth.generator import generate as _generate

    return _generate(*args, **kwargs)


__all__ = ["generate", "GENERATOR_VERSION"]
