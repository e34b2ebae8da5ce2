"""Networks: 3D encoder, PerceiverIO policy, Gaussian regressor, deformation predictor, language and semantic encoders."""
