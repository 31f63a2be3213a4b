"""Cross-validation: train-on-A / test-on-B, and simulator agreement on identical scripts."""
