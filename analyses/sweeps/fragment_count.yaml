# Fig. A.4 (middle): every fragment duplicated x1, x2, x4 (length 3), go-to-target.
name: fragment_count
task: go_to_target
controller: fragments
steps: 500000
seeds: [0, 1, 2]
grid:
  fragments:
    - hvc_core/data/fragments/core_len3.json
    - hvc_core/data/fragments/core_len3_dup2.json
    - hvc_core/data/fragments/core_len3_dup4.json
labels:
  fragments:
    hvc_core/data/fragments/core_len3.json: dup1
    hvc_core/data/fragments/core_len3_dup2.json: dup2
    hvc_core/data/fragments/core_len3_dup4.json: dup4
set:
  log_every: 10000
  checkpoint_every: 50000
