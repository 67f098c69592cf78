"""Safe file readers: restricted unpicklers (MANO, HO-3D meta) and depth PNG codecs; atomic
writes; the lock of a cache entry's computation."""
from sgf_jax.io.files import (DISK_FULL_ERRNOS, DataFileError, atomic_write, cache_lock, is_disk_full,
                              savefig_atomic, write_text_atomic)
from sgf_jax.io.images import (HO3D_DEPTH_SCALE, HO3D_DEPTH_STEP_MM, ImageFormatError,
                               decode_ho3d_depth, encode_ho3d_depth, read_ho3d_depth, read_png,
                               read_uint16_depth, write_ho3d_depth, write_uint16_depth)
from sgf_jax.io.pickles import (PickleFormatError, UnsafePickleError, load_mano_pickle,
                                load_meta_pickle, to_numpy)
