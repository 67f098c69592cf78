"""Objects: the procedural YCB-like library (library.py) and the sphere approximation
(approximation.py) that puts every object into one icosphere topology.

The library's names are imported on first use (PEP 562), so `python -m sgf_jax.objects.library`
runs that module once, as __main__, instead of a second copy beside the one this package imported."""

__all__ = ["OBJECT_NAMES", "SEEN_OBJECTS", "UNSEEN_OBJECTS", "SynthObject", "get_object",
           "object_id", "object_table", "sphere_vertices", "split_object_ids"]


def __getattr__(name):
    if name in __all__:
        from sgf_jax.objects import library
        return getattr(library, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
