//! Synthetic RoboCup@Work scenes (filled in by the synth work).
