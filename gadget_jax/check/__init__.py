"""Collision checking, one set of rules with several backends: JAX (`device`), host (`host`, compiled;
`host_numpy`, its reference), MuJoCo references (`reference`), voxel cubes (`voxels`), the verification
of sampled paths (`samples`), and the metrics computed from verdicts (`metrics`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
