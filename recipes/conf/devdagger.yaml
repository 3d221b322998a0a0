# State-based DevDAgger: the GP novice acts, the expert is queried only where the GP is uncertain.
defaults:
  - protocol: standard
  - novice: gp
  - gate: uncertainty
  - encoder: state_aux    # the visual novice's CNN (env.from_pixels=true): paper | state_aux | spectral | self_supervised
  - logger: csv
  - _self_

seed: 0
env:
  name: CartPole-v1
  from_pixels: false       # true: the novice sees two stacked 64x64 frames ("pixels"), not the state
  frame_size: 64
  frames: 2
  crop: null               # null: the whole frame | cart: the band holding the cart and pole | [top, left, height, width]
  renderer: gymnasium      # gymnasium (its pygame renderer) | fast: torch, drawn from the state at frame_size (same geometry)
  on_nonfinite: raise      # a nan/inf state: raise (stop, naming the step) | skip_episode (end that episode, flag it ("next", "nonfinite"), go on)
device: cpu                # cpu | cuda: where the novice (GP and encoder) lives
expert:
  name: pid                # pid (the paper's) | pd | lqr
  timeout_s: null          # seconds one expert call may take (> 0) before it counts as failed | null: no limit
  retries: 0               # attempts after a failed (raised or timed-out) call, then ExpertUnavailableError: querying stops, the labels so far are kept
collector:
  total_frames: null       # null: the protocol's
  refit_every: 30
  execute_expert: true     # where queried, the expert's action is executed (the paper's choice)
  random_action_prob: 0.0  # DART-style noise: a uniform random action replaces the executed one this often
  num_envs: 1              # > 1: a fleet of envs sharing the expert (SerialEnv); frames count env steps over all envs
  num_workers: 1           # > 1: TorchRL's multi-process collector, each worker with num_envs envs (the novice's weights synced after each batch)
  backend: multiprocessing # multiprocessing | ray: TorchRL's Ray collector (pip install "torchrl-devdagger[ray]")
  ray_address: null        # backend=ray: null starts a local Ray instance; "auto" or "ray://<head>:10001" joins a cluster
dataset:
  max_size: null           # null: collector.total_frames rows (a run cannot take more labels)
  label_mode: expert       # expert | expert_and_novice (the authors' self-labelling, for faithfulness runs)
  when_full: error         # a full dataset: error (refuse new labels) | drop_oldest (ring buffer) | drop_lowest_std (evict the row of lowest novice std when labelled)
evaluation:
  baselines: true          # also evaluate the PID expert and a random policy on the same evaluation seeds
  curve_points: []         # learning curve: evaluate the novice at these fractions of the collection budget, e.g. [0.1, 0.3]
  curve_episodes: 5        # episodes per curve point (the first of the run's evaluation seeds)
diagnostics:
  episodes: 10             # held-out episodes for the calibration figures in results.json (0: none)
  random_action_prob: 0.2  # held-out behaviour: the expert, with this much uniform random action
  figures: false           # true: calibration.png, latent_space.png (visual) / uncertainty_map.png (state)
progress: true
resume: null               # a run folder to continue after a kill

hydra:
  run:
    dir: outputs/devdagger/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/devdagger/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
