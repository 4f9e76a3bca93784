name: none
kalman: true
next_state_only: false
