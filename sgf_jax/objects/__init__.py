"""Objects: the procedural YCB-like library (library.py) and the sphere approximation
(approximation.py) that puts every object into one icosphere topology."""
from sgf_jax.objects.library import (OBJECT_NAMES, SEEN_OBJECTS, UNSEEN_OBJECTS, SynthObject,
                                     get_object, object_id, object_table, sphere_vertices,
                                     split_object_ids)

__all__ = ["OBJECT_NAMES", "SEEN_OBJECTS", "UNSEEN_OBJECTS", "SynthObject", "get_object",
           "object_id", "object_table", "sphere_vertices", "split_object_ids"]
