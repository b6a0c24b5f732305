"""Studies: the CBF ablation, scene-code embeddings, the scan-to-execution pipeline, guidance sweeps, the model choice, and their figures."""
