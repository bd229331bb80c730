# ekalibr-torch: Hydra root config. Override anything on the command line, e.g.
#   ekalibr-torch data=euroc_april stages.run=[init,batch]
#   ekalibr-torch sim=degenerate_pure_rotation data.duration_s=10
# `ekalibr-torch --help` lists every key with its default and meaning.
defaults:
  - data: sim
  - sim: null              # a simulated scenario of configs/sim (sim=NAME), read by data=sim
  - stages: full
  - output: default
  - _self_

seed: 0                    # seed of the simulator and of every random draw
device: cpu            # cpu | cuda
dtype: float64             # precision of the calibration maths (float64 only: the batch has no float32 path)
resume_from: null      # a previous run directory: skipped stages load their result from it
print_table: true      # print the parameter table (with errors vs truth when known) at the end
quiet: false           # true: nothing on the console but errors (app.log in the run dir keeps everything)

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
