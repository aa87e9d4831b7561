"""Training the rotation network on `dvm synth` data (`dvm train`)."""
