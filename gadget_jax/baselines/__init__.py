"""The learned baselines: MPNet (`mpnet`, `mpnet_plan`), DP3 (`dp3`) and their checkpoint registry
(`registry`). MPD is GADGET's network without guidance (`gadget_jax.sampling`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
