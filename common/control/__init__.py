"""Controllers and QPs (the room of ``robot_model``, ``qp_backends``, ``hqp``, ``mpsmc``)."""
