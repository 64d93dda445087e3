"""DecNet: the decoupling network of the paper (torch for training, numpy for inference).

  model       the torch model and its config (imports torch)
  train       training (Fig. 3, Eq. (15)), first-use cache (imports torch)
  infer       streaming numpy inference (no torch)
  checkpoint  safetensors + JSON checkpoints, path-set hash check (no torch)
  report      decoupling quality: direct residual and crosstalk in dB
"""
