defaults:
  - full
  - _self_
run: [intrinsics, init]
