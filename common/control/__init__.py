"""Controllers and their QPs: pinocchio robot model, QP backends, the hierarchical QP (2.2)-(2.3), the MPSMC of chapter 3."""
