"""Camera geometry shared by chapters 2 and 5: the pinhole model (5.1), point
projection, interaction matrices (5.2)-(5.3), polygon features, the occlusion
constraint (5.7)-(5.30) and the state machine of Sec. 5.4."""

from .camera import EyeInHandCamera, PinholeCamera, interaction_matrix, point_feature_terms

__all__ = ["EyeInHandCamera", "PinholeCamera", "interaction_matrix", "point_feature_terms"]
