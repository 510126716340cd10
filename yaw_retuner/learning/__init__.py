"""Learning layer: the only place that imports torch. WaveNet and CNN, normalisation, training, inference."""
