# ekalibr-torch: Hydra root config. Override anything on the command line, e.g.
#   ekalibr-torch data=detections data.path=/path/to/folder stages=[init,batch]
defaults:
  - data: sim
  - stages: full
  - output: default
  - _self_

seed: 0
device: cpu            # cpu | cuda
dtype: float64
resume_from: null      # a previous run directory: skipped stages load their result from it
print_table: true

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
