"""Simulation: time parameterisation of a path (`timing`) and execution in MuJoCo physics (`execution`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
