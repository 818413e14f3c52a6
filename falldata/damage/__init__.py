"""Fall damage: the paper's metrics (tau, f_joint, f_contact, J, N_illegal, ...) per trial,
their statistics and tables (`metrics`)."""
