"""The learned model: configs (`config`), noise schedule (`schedule`), PointNet encoder (`encoder`),
temporal U-Net (`denoiser`), the conditional network (`network`), joint normalisation (`normalize`),
training (`train`), datasets (`data`) and orbax checkpoints (`checkpoint`).

Import from the modules (or `import gadget_jax as gj`); this package re-exports nothing.
"""
