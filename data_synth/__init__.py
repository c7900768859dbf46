"""data_synth: synthetic scenes and targets with known ground truth."""
