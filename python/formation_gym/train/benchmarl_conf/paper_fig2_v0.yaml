# formation_v0 task for BenchMARL: the scenario or fixed-size family, the env options and the
# family's reward weights overridden in training (the SB3 runs' settings: steer mode, the CBF
# shield, a 0.1 s decision period, success held to 1e-3 m, effort weight 2e-3).
scenario: paper_fig2_v0
mode: steer
shield: cbf
action_repeat: 10
success_tol: 0.001
reward:
  effort: 0.002
