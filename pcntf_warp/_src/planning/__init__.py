"""PC-NTF and its baselines: candidates, world-model reranking, time-to-go fields, the projection layer."""
