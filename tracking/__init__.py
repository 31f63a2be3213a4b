"""The force-tracking application of the model (paper Sec. VI-C): the greedy pivot controller
closed loop against a simulator, and its fixed-d baseline. A layer beside `crossval`: it uses
`sims`, `contactqp` and `learning`, and nothing above them."""
