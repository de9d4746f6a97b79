"""The built-in synthetic adverse-condition street world: scene, rendering, dataset and cache."""
