"""Scenes: obstacle primitives and `Scene` (`primitives`), the JSON files (`files`), padded JAX arrays
(`arrays`), the combined MuJoCo model (`mjcf`) and the seeded scene families (`generate`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
