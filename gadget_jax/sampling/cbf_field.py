"""The CBF barrier read from a distance field (`SamplerConfig.cbf_field`; not in the paper): one barrier per
densified state k and robot sphere l instead of one per (state, sphere, voxel) pair.

    h_{k,l}(x) = d(c_l(x_k)) - (eps + r_l)

* ``d``: the trilinear interpolation of `check.field.VoxelField`'s node values, the signed distance to the nearest
  voxel cube (`check.field.field_distance`), built on the device once per query from the CBF's voxels
  (`check.field.voxel_field_device`). At the nodes it is exact below the field's cap (13.5 cm at 3 cm voxels);
  between nodes within sum_c w_c |p - c| of the exact distance (a median 0.5 mm, at most 6.4 mm on a cage's cubes at
  1.5 cm nodes; `check.field.field_distance`). A sphere thus keeps ``eps`` from the cubes, not from
  the balls of radius ``r_vox`` around their centres that `sampling.cbf` uses (those reach up to 1.1 cm past a 3 cm
  cube's face), and every voxel of the set counts at the cost of one: the field of all ~5,000 surface voxels of a
  shelf costs what the encoder's 1,024 do.
* The violation is the same discrete-CBF form as `sampling.cbf.cbf_loss`'s, over states and spheres::

      L = FIELD_CBF_SCALE / (M S) * sum_{k,l} max(0, (1 - alpha) h(x_t) - h(x_{t-1}))^2    (m^2)

  plus the self-collision term of `cbf_loss` unchanged (weighted per voxel pair of the set, as there). The end
  relaxation (`GuideParams.end_taper`) lowers the reach near the pinned ends by the ends' own field distance.

Cost: the pair form pairs every sphere centre near the obstacles with every voxel (pruned by `cbf.reach_grid`); this
form reads 8 nodes per centre, so it is O(M S) a gradient whatever the number of voxels, with no data-dependent loop;
its gradient is autodiff through the FK of the interpolant's own gradient (`field_distance`'s JVP).

Behaviour: each sphere is pushed from its nearest cube only, where the pair form pushes it from every voxel within
reach, so in narrow spaces (shelves, cages, under tables) it needs more, smaller corrections: on the validation sets
6 CBF iterations a guided step beat the pair form's 3, and 3 lost to it (docs/results.md, "The CBF's field form").

`FIELD_CBF_SCALE` makes ``GuideParams.lambda_cbf`` keep its meaning: see its comment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gadget_jax.check.device import interpolate_path
from gadget_jax.check.field import VoxelField, field_distance
from gadget_jax.check.voxels import sphere_voxel_distances
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, fk_spheres
from gadget_jax.sampling.cbf import GuideParams, _self_violation_sum, _tapered_reach, branch

# The field loss's m^2 times this is on the scale of the pair loss's m^4 per (state, sphere, voxel) average, so that one
# lambda_cbf (`cbf.DEFAULT_LAMBDA_CBF`) serves both forms: the median ratio of the two gradients' norms over 720
# samples (`python -m experiments.studies.cbf_field_scale`, 4 validation problems of each of 6 families, fast10_sub2
# without the CBF, 2-core CPU, 2026-12-24) was 0.041 at a scale of 1e-3, and is 1.00 at this one
# (results/studies/cbf_field_scale.json), with a median cosine of 0.91 between the two gradients; per family it is 0.5
# (bookshelf) to 2.1 (bin), since the pair form grows with the voxels' density and the field form does not.
FIELD_CBF_SCALE = 4.1e-5


def field_reach(robot: Robot, g: GuideParams, d_ends: jax.Array, T: int, substeps: int = 1) -> jax.Array:
    """(M, S) the reach eps + r_l of every densified state's spheres, m, relaxed near the pinned ends
    (``g.end_taper``) by the ends' field distances d_ends (2, S). A constant of the loss."""
    return _tapered_reach(g.eps + robot.sphere_radius, lambda: d_ends, T, substeps, g)


def cbf_field_loss(robot: Robot, x_t: jax.Array, x_prev: jax.Array, field: VoxelField, voxels: VoxelSet,
                   g: GuideParams, substeps: int = 1) -> jax.Array:
    """The field form of the discrete-CBF violation (module docstring), a scalar.

    Args:
        robot: the deployed arm.
        x_t: (T, dof) the current trajectory tau_t, rad (a constant).
        x_prev: (T, dof) the candidate next trajectory, rad, ends pinned; the gradient flows through its FK.
        field: the CBF voxels' field (`check.field.voxel_field_device`).
        voxels: the voxels the field was built from (their count weights the self term, as in `cbf_loss`).
        g: guidance parameters (eps, alpha_cbf, end_taper, lambda_self, eps_self).
        substeps: static, states per segment (`interpolate_path`).
    """
    sg = jax.lax.stop_gradient
    fk = jax.vmap(lambda q: fk_spheres(robot, q))
    c_prev = fk(interpolate_path(x_prev, substeps))  # (M, S, 3)
    M, S = c_prev.shape[:2]
    decay = sg(1.0 - g.alpha_cbf)
    d_prev = field_distance(field, c_prev)  # (M, S)
    reach = field_reach(robot, g, sg(jnp.stack([d_prev[0], d_prev[-1]])), x_prev.shape[0], substeps)
    h_prev = d_prev - reach

    def with_t() -> tuple[jax.Array, jax.Array]:  # alpha < 1 only: h_t drops out at alpha = 1 (`branch`)
        c = fk(interpolate_path(sg(x_t), substeps))
        return c, decay * (field_distance(field, c) - reach)

    c_t, h_t = branch(decay != 0, with_t, lambda: (jnp.zeros_like(c_prev), jnp.zeros_like(h_prev)), g.switch("h_t"))
    v = jax.nn.relu(sg(h_t) - h_prev)
    n_valid = jnp.sum(voxels.mask)
    pair_w = sg(g.lambda_self) / (M * S * jnp.maximum(n_valid, 1))  # as `cbf_loss`: per self pair and state
    self_term = branch(pair_w > 0, lambda: pair_w * _self_violation_sum(robot, c_t[::substeps], c_prev[::substeps], g,
                                                                        decay),
                       lambda: jnp.zeros((), c_prev.dtype), g.switch("self"))
    return FIELD_CBF_SCALE * jnp.sum(v * v) / (M * S) + self_term


def cbf_field_loss_reference(robot: Robot, x_t: jax.Array, x_prev: jax.Array, voxels: VoxelSet, g: GuideParams,
                             substeps: int = 1) -> jax.Array:
    """The obstacle term of `cbf_field_loss` (lambda_self = 0) with the exact cube distances of `check.voxels` in place
    of the field (slow; for tests: the two agree where the field's interpolation is exact)."""
    fk = jax.vmap(lambda q: fk_spheres(robot, q))

    def dist(x):
        c = fk(interpolate_path(x, substeps))
        M, S = c.shape[:2]
        return sphere_voxel_distances(c.reshape(-1, 3), jnp.zeros(M * S), voxels).reshape(M, S)

    d_prev = dist(x_prev)
    reach = field_reach(robot, g, jax.lax.stop_gradient(jnp.stack([d_prev[0], d_prev[-1]])), x_prev.shape[0], substeps)
    h_t = (1.0 - g.alpha_cbf) * (jax.lax.stop_gradient(dist(x_t)) - reach)
    v = jax.nn.relu(h_t - (d_prev - reach))
    return FIELD_CBF_SCALE * jnp.sum(v * v) / v.size
