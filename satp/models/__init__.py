"""Neural models: the GRIP++-style predictor, the self-awareness module, baselines."""
