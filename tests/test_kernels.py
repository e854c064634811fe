import numpy as np
import pytest

import jaxmps
from jaxmps.kernels import _lattice_neighbours, lattice_constants, weight
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.operators import number_density, pair_weights

# mps-constants.md: dim, r_e/l0, n0, lambda/l0^2, neighbours
TABLE = [
    (2, 2.1, 6.5397, 1.3884, 12),
    (2, 3.1, 18.9764, 2.4485, 28),
    (2, 4.0, 35.6092, 3.7071, 44),
    (3, 2.1, 14.4186, 1.7017, 32),
    (3, 3.1, 54.3212, 3.2434, 122),
]


@pytest.mark.parametrize("dim,re,n0,lam,count", TABLE)
def test_lattice_constants_match_table(dim, re, n0, lam, count):
    got_n0, got_lam, got_count = lattice_constants(dim, re)
    assert got_n0 == pytest.approx(n0, abs=1e-4)
    assert got_lam == pytest.approx(lam, abs=1e-4)
    assert got_count == count


def test_weight_is_zero_outside_and_at_zero():
    w = np.asarray(weight(np.array([0.0, 0.5, 1.0, 2.0, 3.0]), 2.0))
    np.testing.assert_allclose(w, [0.0, 3.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize("lattice", ["square", "hexagonal"])
@pytest.mark.parametrize("dim", [2, 3])
def test_n0_of_the_scene_lattice_equals_table(dim, lattice):
    # The number density of an interior particle of an actual scene's initial lattice.
    scene = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.2, height=0.2, depth=0.2, dim=dim, lattice=lattice)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position)
    geom = pair_geometry(scene.state.position, nbrs.idx, far=1.0)
    for ratio in (2.1, 3.1):
        n = np.asarray(number_density(pair_weights(geom, ratio * scene.spec.l0)))
        pos = np.asarray(scene.state.position)
        centre = np.argmin(np.linalg.norm(pos - np.array([0.1] * (dim - 1) + [0.1]), axis=1))
        assert n[centre] == pytest.approx(lattice_constants(dim, ratio, lattice)[0], rel=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_close_packed_lattice_has_the_square_volume_per_particle_and_its_own_constants(dim):
    """Triangular (2D) and face-centred cubic (3D) lattices of volume l0^d per particle: nearest distance
    (2/sqrt 3)^(1/2) = 1.0746 and 2^(1/6) = 1.1225 spacings, 6 and 12 nearest neighbours, and n0 from
    their own neighbourhoods, not the square lattice's."""
    offsets, r, _ = _lattice_neighbours(dim, 1.2, "hexagonal")
    nearest, count = (1.0746, 6) if dim == 2 else (1.1225, 12)
    assert r.min() == pytest.approx(nearest, abs=1e-4)
    assert np.sum(r < r.min() + 1e-6) == count
    # volume per particle: the count within a large radius against the ball's volume
    _, r_far, _ = _lattice_neighbours(dim, 12.0, "hexagonal")
    ball = np.pi * 12.0**2 if dim == 2 else 4.0 / 3.0 * np.pi * 12.0**3
    assert (len(r_far) + 1) / ball == pytest.approx(1.0, rel=0.02)
    assert lattice_constants(dim, 2.1, "hexagonal")[0] != pytest.approx(lattice_constants(dim, 2.1)[0], rel=1e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_close_packed_walls_continue_the_fluid_lattice(dim):
    """On the hexagonal lattice the walls and dummies are the fluid's lattice continued: every fluid
    particle more than the Laplacian radius below the surface has the interior's number density, at the
    floor and the side walls too, and the tank is its own mirror image."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.2, height=0.2, depth=0.2, dim=dim,
                               lattice="hexagonal")
    pos = np.asarray(scene.state.position)
    fluid = np.asarray(scene.state.kind) == jaxmps.FLUID
    search = make_neighbor_search(scene.spec)
    geom = pair_geometry(scene.state.position, search.allocate(scene.state.position).idx, far=1.0)
    for ratio in (2.1, 3.1):
        n = np.asarray(number_density(pair_weights(geom, ratio * scene.spec.l0)))
        deep = fluid[: len(n)] & (pos[: len(n), -1] < scene.info["water_depth"] - ratio * scene.spec.l0)
        assert deep.sum() > 10
        np.testing.assert_allclose(n[deep], lattice_constants(dim, ratio, "hexagonal")[0], rtol=1e-5)
    width = pos[fluid, 0].min() + pos[fluid, 0].max()  # the mirror line, twice
    mirrored = pos.copy()
    mirrored[:, 0] = width - pos[:, 0]
    from scipy.spatial import cKDTree

    assert cKDTree(pos).query(mirrored)[0].max() < 1e-4 * scene.spec.l0  # float32 positions
