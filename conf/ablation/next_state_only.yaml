# the paper's third ablation: only the t+1 branch, trained to predict the next ego state;
# the NMPC tracks it directly, without temporal planner and EKF
name: next_state_only
kalman: false
next_state_only: true
