env:
  task: Door
  views: front
  image_size: 64
  horizon: 500
  action_repeat: 2
  control_freq: 20
  controller: OSC_POSE
  hand_box: true
  reward_shaping: true
  hard_reset: false
  render:
    antialias: false
    reflections: false
    shadows: true
    retries: 3
  occlusion:
    front_wall_x: 0.25
    front_wall_top: 1.25
    front_wall_width: 0.45
    divider_top: 1.3
    divider_length: 0.3
    cross: true
    thickness: 0.004
    cube_x: 0.15
    cube_y: 0.2
    cube_gap: 0.05
agent:
  model:
    cnn_depth: 16
    deter: 200
    stoch: 30
    hidden: 200
    reward_layers: 2
    reward_units: 200
    min_std: 0.1
    free_nats: 1.0
    kl_balance: 0.8
    kl_scale: 1.0
    lr: 0.0006
    grad_clip: 100.0
  behavior:
    horizon: 15
    gamma: 0.99
    lam: 0.95
    actor_lr: 8.0e-05
    value_lr: 8.0e-05
    layers: 4
    units: 200
    grad_clip: 100.0
    init_std: 5.0
    min_std: 0.0001
    mean_scale: 5.0
    actor_entropy: 0.0003
    return_norm: true
    target_every: 100
  viewpoint:
    mode: none
    candidates: '3'
    layers: 2
    units: 200
    lr: 0.0003
    value_steps: 1
    value_states: 32
    pool_stride: 10
    pool_episodes: 200
    sample_train: true
    sample_test: false
  expl_noise: 0.3
  precision: bf16
  adam_eps: 1.0e-07
  device: auto
steps: 6000
prefill: 2000
prefill_policy: mixed
prefill_noise: 0.1
train_every: 1000
train_steps: 100
model_warmup: 200
batch_size: 16
batch_length: 32
test_every: 2000
test_episodes: 2
seed: 0
synthesis:
  name: oracle
  checkpoint: ''
  options: {}
