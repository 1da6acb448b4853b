"""V-JEPA 2 (placeholder, being written)."""

VJEPA2_ARCHS: dict = {}


def build_vjepa2(name, weights, **options):
    raise ValueError(f"encoder {name!r}: V-JEPA 2 loading is not available yet")
