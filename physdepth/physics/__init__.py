"""Scattering physics without training: red-channel attenuation and the dark-channel prior.

The bottom floor of the models and losses: pure tensor functions, no network."""
