defaults:
  - full
  - _self_
run: [frontend, intrinsics, init]  # stages to run: initialisation only (no batch)
