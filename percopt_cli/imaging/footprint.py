"""What building a renderer needs: its background drawn once, supersampled, its noise banks and tables.

Measured with tracemalloc (tests/test_resources.py checks the estimate against a fresh
renderer's peak); the simulate and gen-data footprints add it.
"""

from __future__ import annotations

RENDER_SETUP_PER_PIXEL = 8_000  # the renderer draws its background 4x4-supersampled: ~7 KB per pixel at peak
RENDER_SETUP_FIXED = 40_000_000  # ... plus its noise banks and coverage tables (39 MiB in all at 64 px)


def render_setup_bytes(camera_size: int) -> int:
    """Peak bytes of building the renderer (its background, drawn once, supersampled; its banks and tables)."""
    return RENDER_SETUP_FIXED + RENDER_SETUP_PER_PIXEL * camera_size * camera_size
