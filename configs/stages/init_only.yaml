defaults:
  - full
  - _self_
run: [frontend, intrinsics, init]
