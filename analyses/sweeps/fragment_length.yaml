# Fig. A.4 (left): fragment length 1, 3, 5, 10 control steps, core four skills, go-to-target.
name: fragment_length
task: go_to_target
controller: fragments
steps: 500000
seeds: [0, 1, 2]
grid:
  fragments:
    - hvc_core/data/fragments/core_len1.json
    - hvc_core/data/fragments/core_len3.json
    - hvc_core/data/fragments/core_len5.json
    - hvc_core/data/fragments/core_len10.json
labels:
  fragments:
    hvc_core/data/fragments/core_len1.json: len1
    hvc_core/data/fragments/core_len3.json: len3
    hvc_core/data/fragments/core_len5.json: len5
    hvc_core/data/fragments/core_len10.json: len10
set:
  log_every: 10000
  checkpoint_every: 50000
