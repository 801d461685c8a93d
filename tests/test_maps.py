"""torch_sh.maps: the map geometry, moved out of torch_sh.projection (its accuracy is
tested against the NumPy oracle in tests/test_projection.py, through the re-exports)."""

import pytest
import torch

import torch_sh
from torch_sh import maps, projection

PUBLIC = ("latlong_directions", "latlong_solid_angles", "cube_directions",
          "cube_solid_angles", "angular_directions", "angular_solid_angles")


def test_old_import_paths_are_the_same_objects():
    """Code that imports the geometry from torch_sh.projection keeps working, and reads
    the same functions and the same caches (clearing one clears the other)."""
    for name in PUBLIC:
        assert getattr(projection, name) is getattr(maps, name), name
        assert name in projection.__all__ and name in maps.__all__, name
    assert projection.LAYOUTS is maps.LAYOUTS
    assert projection._cube_geometry is maps._cube_geometry
    assert projection._pixel_geometry is maps._pixel_geometry
    assert torch_sh.maps is maps


def test_maps_imports_only_internals():
    """The geometry is below the projections: its own imports are torch and the package's
    internals (``_cache``, ``_numerics``), not ``projection`` or ``basis``."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(maps))
    local = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}
    assert local and all(m.startswith("_") for m in local), local


@pytest.mark.parametrize("S", [1, 3, 8])
def test_every_layout_tiles_the_sphere(S):
    for w in (maps.latlong_solid_angles(S, 2 * S), maps.cube_solid_angles(S),
              maps.angular_solid_angles(S)):
        assert abs(float(w.sum()) - 4 * torch.pi) < 1e-12


@pytest.mark.parametrize("bad", [0, -2, 2.0, True, "8"])
def test_sizes_must_be_positive_ints(bad):
    for fn in (maps.cube_directions, maps.angular_solid_angles,
               lambda n: maps.latlong_directions(n, 8)):
        with pytest.raises(ValueError, match=r"must be a positive int, got"):
            fn(bad)
