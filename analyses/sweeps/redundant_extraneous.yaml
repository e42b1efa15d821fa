# Fig. A.4 (right): core four + functionally similar behaviours (2 turns + 2 walk-turns)
# against core four + unrelated ones (2 jumps + 2 about-faces), equal sizes, go-to-target.
# The two libraries come with the skills of the skill-library issue (not shipped yet).
name: redundant_extraneous
task: go_to_target
controller: fragments
steps: 500000
seeds: [0, 1, 2]
grid:
  fragments:
    - hvc_core/data/fragments/redundant.json
    - hvc_core/data/fragments/extraneous.json
labels:
  fragments:
    hvc_core/data/fragments/redundant.json: redundant
    hvc_core/data/fragments/extraneous.json: extraneous
set:
  log_every: 10000
  checkpoint_every: 50000
