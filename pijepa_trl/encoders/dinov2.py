"""DINOv2 (placeholder, being written)."""

DINOV2_ARCHS: dict = {}


def build_dinov2(name, weights, **options):
    raise ValueError(f"encoder {name!r}: DINOv2 loading is not available yet")
