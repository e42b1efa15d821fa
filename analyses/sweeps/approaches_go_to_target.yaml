# Fig. 6 (go-to-target): control fragments, switching and steerable controllers.
name: approaches_go_to_target
task: go_to_target
controller: fragments
steps: 1000000
seeds: [0, 1, 2]
grid:
  controller: [fragments, switching, steerable]
set:
  log_every: 10000
  checkpoint_every: 50000
