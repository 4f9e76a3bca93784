# the paper's first ablation: the EKF over the predicted states switched off
name: no_kalman
kalman: false
next_state_only: false
