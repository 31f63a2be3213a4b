"""drc: deformable-rigid contact data, models and the Contact Quadratic Program."""

__version__ = "0.1.0"
