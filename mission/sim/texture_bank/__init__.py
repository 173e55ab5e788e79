"""Training scenes textured from real photo crops (``../shared/data``), so the terrain classifier
learns more than one generator's look: :mod:`.bank` cuts the labelled crops, :mod:`.retexture`
paints a synthetic scene's classes with them, :mod:`.sensor` randomises the camera, and
:mod:`.bundles` writes survey bundles with ground truth for ``dropzone train-terrain``."""

from mission.sim.texture_bank.bank import CROPS_JSON, Crop, TextureBank, load_bank

__all__ = ["CROPS_JSON", "Crop", "TextureBank", "load_bank"]
