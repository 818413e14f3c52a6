"""Fall damage: the paper's metrics (tau, f_joint, f_contact, J, N_illegal, ...) of one trial
(`metrics`), and the table of many trials with paired comparisons (`tables`)."""
