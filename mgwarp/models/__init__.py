"""Networks: 3D encoder, PerceiverIO policy, Gaussian regressor, deformation predictor, language and semantic encoders; the
policy's inputs (observation) and its action space (actions)."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["actions", "agent", "encoder", "gaussians", "language", "observation", "perceiver", "semantic"]
