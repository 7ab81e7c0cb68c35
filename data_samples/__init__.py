"""Small data the project makes itself: the rendered toy room (see `data_samples.generate`)."""

from __future__ import annotations

from pathlib import Path

#: The committed rendered scene (images/, gt/cameras.json, gt/depth/*.npy, gt/scene.json).
TOY_ROOM_DIR = Path(__file__).resolve().parent / "toy_room"

__all__ = ["TOY_ROOM_DIR"]
