"""Camera geometry shared by chapters 2 and 5: the pinhole model (5.1), point
projection, interaction matrices (5.2), and the eye-in-hand camera of the slave."""

from .camera import EyeInHandCamera, PinholeCamera, interaction_matrix, point_feature_terms

__all__ = ["EyeInHandCamera", "PinholeCamera", "interaction_matrix", "point_feature_terms"]
