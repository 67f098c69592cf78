"""Joint-order conversions (SPEC 7, 9)."""
import jax.numpy as jnp
import numpy as np

from sgf_jax.hands import joints as J


def test_conversions_are_inverse():
    x = np.random.default_rng(0).normal(size=(4, 21, 3))
    np.testing.assert_array_equal(J.canonical_to_ho3d(J.ho3d_to_canonical(x)), x)
    np.testing.assert_array_equal(J.ho3d_to_canonical(J.canonical_to_ho3d(x)), x)
    np.testing.assert_array_equal(J.canonical_to_dexycb(J.dexycb_to_canonical(x)), x)
    assert sorted(J.HO3D_TO_CANONICAL.tolist()) == list(range(21))


def test_ho3d_to_canonical_matches_spec_names():
    ho3d_names = (["wrist"] + [f"index_{k}" for k in ("mcp", "pip", "dip")]
                  + [f"middle_{k}" for k in ("mcp", "pip", "dip")]
                  + [f"little_{k}" for k in ("mcp", "pip", "dip")]
                  + [f"ring_{k}" for k in ("mcp", "pip", "dip")]
                  + [f"thumb_{k}" for k in ("mcp", "pip", "dip")]
                  + [f"{f}_tip" for f in ("thumb", "index", "middle", "ring", "little")])
    assert [ho3d_names[i] for i in J.HO3D_TO_CANONICAL] == list(J.CANONICAL_NAMES)


def test_mano16_to_canonical_places_joints_and_tips():
    j16 = np.arange(48.0).reshape(16, 3)
    tips = 100 + np.arange(15.0).reshape(5, 3)
    out = J.mano16_to_canonical(j16, tips)
    np.testing.assert_array_equal(out[J.MANO16_CANONICAL_SLOT], j16)
    np.testing.assert_array_equal(out[J.CANONICAL_TIP_SLOTS], tips)
    out_j = J.mano16_to_canonical(jnp.asarray(j16), jnp.asarray(tips))
    np.testing.assert_array_equal(np.asarray(out_j), out)
    # canonical parents: every finger chain hangs off the wrist in MCP -> tip order
    for f in range(5):
        mcp = J.HO3D_TO_CANONICAL[1 + 4 * f]
        assert mcp < 16 and J.MANO_PARENTS[mcp] == 0
