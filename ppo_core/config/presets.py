"""Named starting configurations: the notebook's exact settings, our tuned fast one and small demos.

Presets are plain :class:`~ppo_core.config.ppo_config.PPOConfig` values so the dashboard, the CLI and the benchmarks
all start from the same numbers; :func:`get_preset` hands out copies so one caller's edits never leak into
another's run.
"""

from __future__ import annotations

import dataclasses

from ppo_core.common.seeds import SELECTION_SEED
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError

# The seed notebook's run_ppo(), field by field. Every value is spelled out (not left to PPOConfig's
# defaults) so that changing a default can never silently change what "the notebook" means.
# Two things the notebook does are deliberately not reproduced, because they are bugs rather than settings:
# it stores the clipped action but the log-prob of the unclipped sample (so an update's first ratio is not
# 1 wherever an action was clipped), and gym.make_vec's default NEXT_STEP autoreset gives it one "ghost"
# step after every episode end (the action ignored, reward 0, not done, GAE bootstrapping from the terminal
# to the reset observation). Ours stores the raw action with its log-prob and uses SAME_STEP; with those
# two fixes this preset learns faster than the notebook on the same budget (BENCHMARKS.md, "Preset quality:
# `seed` learns like the notebook").
SEED = PPOConfig(
    env_id="LunarLanderContinuous-v3",
    num_envs=16,
    vector_mode="sync",  # gym.make_vec's default for registered envs
    bootstrap_truncation=False,  # the notebook treats a time-limit truncation as a death
    num_steps=256,  # steps_per_rollout 4096 // 16 envs
    gamma=0.99,
    gae_lambda=0.95,
    total_timesteps=10_000_000,
    learning_rate=1e-4,
    lr_schedule="constant",
    update_epochs=10,
    num_minibatches=32,  # minibatch of 4096 // 32 = 128
    max_grad_norm=None,
    target_kl=None,
    adam_eps=1e-8,  # torch.optim.Adam's default
    clip_coef=0.2,
    clip_vloss=False,
    vf_coef=0.5,
    ent_coef=0.001,
    norm_adv=True,
    hidden_size=128,
    num_layers=2,
    activation="relu",
    log_std_init=-0.5,
    ortho_init=False,
    norm_obs=False,
    reward_mode="standardize_rollout",  # rewards z-scored over each rollout before GAE
    seed=0,
    target_return=275,  # "Solved" once the 100-episode mean reaches 275
    best_min_return=225,  # best model saved only above 225
)

# What the presets with a budget hand over (ppo_core/training/evaluations.py): the weights whose periodic evaluation on
# their own seeds scored best, measured at the end on the standard seeds. A run shorter than eval_every evaluates
# nothing and delivers final.pt. The cost of the evaluations is in BENCHMARKS.md ("Delivered checkpoint").
DELIVER_BEST = {"deliver": "best_eval", "eval_seed": SELECTION_SEED}

# Tuned for the least wall-clock to a deterministic mean return >= 200 over 100 seeds on a 2-core CPU
# (trials in docs/benchmarks-archive.md §3; the result in BENCHMARKS.md, "Time to solve: `fast` vs
# Stable-Baselines3"). Stepping 16 Box2D envs costs more CPU than this update (10 epochs x 8 minibatches of 256
# on 64-unit nets), so sample efficiency is the lever: the long horizon below is what turns a hovering agent into
# a landing one, and observation/return normalisation keep lr 3e-4 stable.
FAST = SEED.replace(
    bootstrap_truncation=True,
    num_steps=128,
    gamma=0.999,  # the landing bonus comes late; a short horizon teaches hovering
    gae_lambda=0.98,
    total_timesteps=1_000_000,
    learning_rate=3e-4,
    lr_schedule="linear",  # a shrinking step lets the policy settle above 200 instead of wobbling around it
    update_epochs=10,
    num_minibatches=8,
    max_grad_norm=0.5,
    clip_coef=0.2,
    ent_coef=0.0,
    hidden_size=64,
    activation="tanh",
    log_std_init=-0.5,
    ortho_init=True,
    norm_obs=True,
    reward_mode="scale_returns",
    target_return=None,
    best_min_return=None,
    eval_every=100_000,  # 10 evaluations of 20 episodes in the 1M budget (the lander's episodes are short)
    eval_episodes=20,
    **DELIVER_BEST,
)

# `fast` on both cores, with a wider critic: the least wall-clock to a landed lander on a 2-core CPU.
# workers=2 learns bit for bit like workers=1 (a second process steps half of the envs and takes the critic's
# gradient steps), so the learning settings are tuned by env steps to solve, which machine load does not change;
# the second core then buys the wall-clock. Re-tuned by the lab's own seed-robust search
# (bench/sweeps/fastest-tts.yaml: Optuna, objective time_to_solve, each trial seeds 0-4 valued by the IQM of
# their steps to solve; this is its trial 8, picked for the lowest worst seed) and then measured on held-out
# seeds 100-109: a lower learning rate, a longer GAE horizon and more, smaller Adam steps (8 epochs of 32
# minibatches of 64) need fewer env steps to land and cost more CPU per step, about the same CPU to solved as
# the settings before (BENCHMARKS.md, "Held-out seeds"). Everything else, including the annealed 1M-step budget,
# is `fast`'s: a user who lets it run to the end gets a settled lander, not a lucky peak.
FASTEST = FAST.replace(
    workers=2,
    learning_rate=2.64e-4,
    gae_lambda=0.989,
    num_minibatches=32,
    update_epochs=8,
    critic_layers="128,128",
)

# The best final lander: the settings `fastest` had before its re-tune (its 128-unit critic, 16
# minibatches) with a larger step (lr 4.2e-4, still annealed to zero), a little entropy (0.0026) and 10 epochs.
# Found by the lab's own seed-robust search (bench/sweeps/best-search.yaml: Optuna, each trial seeds 0-2 at 1M
# steps, valued by the IQM of their final policies' deterministic evaluations; its trial 2), then measured on
# held-out seeds: BENCHMARKS.md, "Held-out seeds". Its number is the final policy at the end of the 1M-step
# budget, not the time to land; on two cores like `fastest`.
BEST = FAST.replace(
    workers=2,
    learning_rate=4.2e-4,
    ent_coef=0.0026,
    num_minibatches=16,
    update_epochs=10,
    critic_layers="128,128",
)

# A quick continuous-control demo: Pendulum learns in about 100k steps (settings after RL Zoo's).
PENDULUM = PPOConfig(
    env_id="Pendulum-v1",
    num_envs=4,
    num_steps=512,
    gamma=0.9,
    gae_lambda=0.95,
    total_timesteps=150_000,
    learning_rate=1e-3,
    update_epochs=10,
    num_minibatches=32,
    max_grad_norm=0.5,
    ent_coef=0.0,
    hidden_size=64,
    activation="tanh",
    log_std_init=0.0,
    ortho_init=True,
    norm_obs=True,
    reward_mode="scale_returns",
    bootstrap_truncation=True,
    target_return=-200,
    checkpoint_history_every=10_000,  # 15 snapshots of a short run, to watch it learn
)

# A discrete-action demo that reaches the 500-step cap within a minute or two of CPU time.
CARTPOLE = PPOConfig(
    env_id="CartPole-v1",
    num_envs=8,
    num_steps=32,
    gamma=0.98,
    gae_lambda=0.8,
    total_timesteps=100_000,
    learning_rate=1e-3,
    lr_schedule="linear",
    update_epochs=20,
    num_minibatches=1,
    max_grad_norm=0.5,
    ent_coef=0.0,
    hidden_size=64,
    activation="tanh",
    ortho_init=True,
    norm_obs=False,
    reward_mode="none",
    bootstrap_truncation=True,
    target_return=475,
    checkpoint_history_every=5_000,  # 20 snapshots of a short run, to watch it learn
)

# MuJoCo: RL Baselines3 Zoo's tuned PPO settings (hyperparams/ppo.yml, HalfCheetah-v3; the v5 env
# is the same robot and reward), field by field in our terms: one env, 512 steps per rollout, minibatches of
# 64, separate 256x256 ReLU actor and critic, log std -2, no orthogonal init, VecNormalize's observation +
# return normalisation (clip 10), SB3's timeout bootstrapping.
# One difference stays: its Gaussian's mean is tanh-squashed (SB3's is not, and clips the action instead: that is
# gaussian_mean='linear', not measured on this preset).
HALFCHEETAH = PPOConfig(
    env_id="HalfCheetah-v5",
    num_envs=1,
    num_steps=512,
    gamma=0.98,
    gae_lambda=0.92,
    total_timesteps=1_000_000,
    learning_rate=2.0633e-05,
    update_epochs=20,
    num_minibatches=8,  # 512 / 64
    max_grad_norm=0.8,
    clip_coef=0.1,
    vf_coef=0.58096,
    ent_coef=0.000401762,
    actor_layers="256,256",
    critic_layers="256,256",
    activation="relu",
    log_std_init=-2.0,
    ortho_init=False,
    norm_obs=True,
    reward_mode="scale_returns",
    bootstrap_truncation=True,
    eval_every=100_000,  # 10 evaluations of 10 episodes (1,000 steps each) in the 1M budget
    eval_episodes=10,
    **DELIVER_BEST,
)
# Hopper-v5 takes CleanRL's ppo_continuous_action settings instead: with RL Zoo's Hopper settings both PPO Lab and
# SB3 stand still at ~1,000 (the healthy reward) through 1M steps on every seed measured, while these hop to
# ~3,000 (BENCHMARKS.md): 2048 steps, minibatches of 64, 10 epochs, lr 3e-4 annealed, GAE 0.95,
# clipped value loss, 64x64 tanh actor and critic with orthogonal init, log std 0, observation + return
# normalisation.
HOPPER = PPOConfig(
    env_id="Hopper-v5",
    num_envs=1,
    num_steps=2048,
    gamma=0.99,
    gae_lambda=0.95,
    total_timesteps=1_000_000,
    learning_rate=3e-4,
    lr_schedule="linear",
    update_epochs=10,
    num_minibatches=32,  # 2048 / 64
    max_grad_norm=0.5,
    clip_coef=0.2,
    clip_vloss=True,
    vf_coef=0.5,
    ent_coef=0.0,
    actor_layers="64,64",
    critic_layers="64,64",
    activation="tanh",
    log_std_init=0.0,
    ortho_init=True,
    norm_obs=True,
    reward_mode="scale_returns",
    bootstrap_truncation=True,
    eval_every=100_000,  # 10 evaluations of 10 episodes in the 1M budget
    eval_episodes=10,
    **DELIVER_BEST,
)
# BipedalWalker-v3 after RL Zoo: 32 envs x 2048 steps, minibatches of 64, 10 epochs, lr 3e-4,
# clip 0.18, gamma 0.999, GAE 0.95, normalisation, 5M steps; the rest SB3's defaults (64x64 tanh, orthogonal
# init, log std 0, gradient norm 0.5, vf 0.5, no entropy bonus).
BIPEDALWALKER = PPOConfig(
    env_id="BipedalWalker-v3",
    num_envs=32,
    num_steps=2048,
    gamma=0.999,
    gae_lambda=0.95,
    total_timesteps=5_000_000,
    learning_rate=3e-4,
    update_epochs=10,
    num_minibatches=1024,  # 65536 / 64
    max_grad_norm=0.5,
    clip_coef=0.18,
    vf_coef=0.5,
    ent_coef=0.0,
    hidden_size=64,
    num_layers=2,
    activation="tanh",
    log_std_init=0.0,
    ortho_init=True,
    norm_obs=True,
    reward_mode="scale_returns",
    bootstrap_truncation=True,
    eval_every=262_144,  # 19 evaluations of 10 episodes in the 5M budget (every 4 rollouts of 65,536 steps)
    eval_episodes=10,
    **DELIVER_BEST,
)

# Partially observed tasks (mask_velocity, as RL Zoo's *NoVel envs) for recurrent policies. The settings are RL
# Zoo's ppo_lstm.yml ones where PPO Lab has them (sb3-contrib's MlpLstmPolicy: an LSTM, then 64x64 tanh MLPs,
# a critic LSTM of its own, orthogonal init, max_grad_norm 0.5); its clip-range schedule and gSDE are not
# here. BENCHMARKS.md has what they reach against sb3-contrib's RecurrentPPO on the same seeds.
_MEMORY = {"mask_velocity": True, "recurrent": "lstm", "rnn_hidden_size": 64, "critic_rnn": True}

# The hub agent's policy (sb3/ppo_lstm-CartPoleNoVel-v1, 500.00 +- 0.00): observations normalised, raw rewards,
# ReLU, no orthogonal init, one 64-unit layer after the LSTMs. Judged as the hub agent is, by the deterministic
# policy: every 5,000 steps 10 evaluation episodes, and once they reach 475 the standard evaluation (100 episodes)
# confirms and the run stops. (The 100-episode training mean of the stochastic policy lags it: as the stopping
# rule, with tanh and scaled returns, no seed stopped in 150,000 steps.) Steps to solve per seed, and RecurrentPPO
# on the same seeds: BENCHMARKS.md, "Recurrent PPO: CartPole without velocities".
CARTPOLE_NOVEL = CARTPOLE.replace(
    **_MEMORY,
    activation="relu",
    ortho_init=False,
    num_layers=1,
    norm_obs=True,
    eval_every=5_000,
    eval_episodes=10,
    stop_when_solved=True,
    total_timesteps=150_000,  # well past the slowest seed measured: room for a slower one
    checkpoint_history_every=10_000,
)

PENDULUM_NOVEL = PENDULUM.replace(
    **_MEMORY,
    num_envs=4,
    num_steps=1024,
    update_epochs=10,
    num_minibatches=32,  # SB3's batch_size 128: each env's 1024 steps cut into 8 sequences of 128
    learning_rate=1e-3,
    gamma=0.9,
    gae_lambda=0.95,
    norm_obs=False,
    reward_mode="none",
    total_timesteps=100_000,
)

# LunarLanderContinuous without its velocities (RL Zoo's LunarLanderContinuousNoVel: 16 envs, 1024 steps,
# batch 64, 4 epochs, gamma 0.999, GAE 0.98, ent_coef 0.01); minibatches of whole env sequences here.
LANDER_NOVEL = SEED.replace(
    **_MEMORY,
    bootstrap_truncation=True,
    num_envs=16,
    num_steps=1024,
    gamma=0.999,
    gae_lambda=0.98,
    learning_rate=3e-4,
    update_epochs=4,
    num_minibatches=64,  # each env's 1024 steps cut into 4 sequences of 256
    max_grad_norm=0.5,
    ent_coef=0.01,
    hidden_size=64,
    activation="tanh",
    log_std_init=0.0,
    ortho_init=True,
    total_timesteps=3_000_000,
    target_return=None,
    best_min_return=None,
)

# Atari from pixels after CleanRL's ppo_atari.py (the PPO paper's Atari settings): 8 envs x 128 steps, 4
# minibatches x 4 epochs, lr 2.5e-4 annealed, clip 0.1, entropy 0.01, value clipping, grad norm 0.5, Adam eps
# 1e-5, orthogonal init, the Nature CNN shared by actor and critic. Frames: AtariPreprocessing (30 no-ops,
# frame skip 4 with max-pooling, 84x84 grey), 4 stacked; rewards clipped to their sign for training (episodes
# report the game's score); a lost life ends the advantage (EpisodicLife), evaluation plays whole games.
# total_timesteps counts agent steps, as CleanRL's 10M does (x4 frames each). Sticky actions stay at v5's 0.25.
# A checkpoint holds 1.7M weights plus Adam's moments (~20 MB): 10 history copies, every 1M steps.
ATARI = PPOConfig(
    env_id="ALE/Breakout-v5",
    num_envs=8,
    num_steps=128,
    gamma=0.99,
    gae_lambda=0.95,
    total_timesteps=10_000_000,
    learning_rate=2.5e-4,
    lr_schedule="linear",
    update_epochs=4,
    num_minibatches=4,
    max_grad_norm=0.5,
    adam_eps=1e-5,
    clip_coef=0.1,
    clip_vloss=True,
    vf_coef=0.5,
    ent_coef=0.01,
    norm_adv=True,
    encoder="cnn",
    shared_encoder=True,
    ortho_init=True,
    norm_obs=False,
    reward_mode="sign",
    bootstrap_truncation=True,
    frame_skip=4,
    resize=84,
    grayscale=True,
    frame_stack=4,
    terminal_on_life_loss=True,
    checkpoint_history_every=1_000_000,
    checkpoint_history_max=10,
)

# CarRacing-v3 from pixels after RL Zoo's CarRacing PPO (ppo.yml): frame skip 2, 64x64 grey, 2 frames stacked,
# 8 envs x 512 steps, minibatches of 128 x 10 epochs, lr 1e-4 annealed, return scaling (its norm_reward), grad
# norm 0.5, log std -2, GELU heads of 256 on a shared CNN, 4M steps. Not reproduced: its gSDE exploration
# (use_sde); ours is the plain state-independent Gaussian. Frame skip max-pools the last two frames
# (Gymnasium's MaxAndSkipObservation) where RL Zoo's FrameSkip keeps the last.
CARRACING = PPOConfig(
    env_id="CarRacing-v3",
    num_envs=8,
    num_steps=512,
    gamma=0.99,
    gae_lambda=0.95,
    total_timesteps=4_000_000,
    learning_rate=1e-4,
    lr_schedule="linear",
    update_epochs=10,
    num_minibatches=32,
    max_grad_norm=0.5,
    clip_coef=0.2,
    vf_coef=0.5,
    ent_coef=0.0,
    encoder="cnn",
    shared_encoder=True,
    actor_layers="256",
    critic_layers="256",
    activation="gelu",
    log_std_init=-2.0,
    ortho_init=False,
    norm_obs=False,
    reward_mode="scale_returns",
    bootstrap_truncation=True,
    frame_skip=2,
    resize=64,
    grayscale=True,
    frame_stack=2,
    checkpoint_history_every=400_000,
    checkpoint_history_max=10,
)

# MinAtar (envs/minatar.py: 10x10 grids of object channels, MinAtar/Breakout-v1 and the other four games) after
# the PPO of Pgx's MinAtar example (itself after PureJaxRL): 128 steps per env, 3 epochs, lr 3e-4, clip 0.2 (the
# value clipped too), entropy 0.01, GAE 0.95, gamma 0.99, grad norm 0.5, Adam eps 1e-5; on MinAtar's own network
# body (one 3x3 convolution of 16 + 128 units, the grid CNN) shared by actor and critic with linear heads, as
# its AC(lambda) baseline. Scaled to a CPU: 16 envs (Pgx: 4096) and minibatches of 512 (4 per rollout), 1M
# steps (Pgx: 20M); lr annealed. Rewards are MinAtar's own 0 / +1 (no scaling), episodes capped at 10,000
# steps (a truncation, bootstrapped). A periodic 10-episode deterministic evaluation every 100k steps draws
# the score curve and chooses the delivered checkpoint.
MINATAR = PPOConfig(
    env_id="MinAtar/Breakout-v1",
    num_envs=16,
    num_steps=128,
    gamma=0.99,
    gae_lambda=0.95,
    total_timesteps=1_000_000,
    learning_rate=3e-4,
    lr_schedule="linear",
    update_epochs=3,
    num_minibatches=4,
    max_grad_norm=0.5,
    adam_eps=1e-5,
    clip_coef=0.2,
    clip_vloss=True,
    vf_coef=0.5,
    ent_coef=0.01,
    norm_adv=True,
    encoder="grid_cnn",
    shared_encoder=True,
    ortho_init=True,
    norm_obs=False,
    reward_mode="none",
    bootstrap_truncation=True,
    eval_every=100_000,
    eval_episodes=10,
    **DELIVER_BEST,
    checkpoint_history_every=100_000,
    checkpoint_history_max=10,
)

#: Every named preset with the line the Train page and ``train --help`` show beside it, in display order (the
#: notebook's first): one table, so a preset cannot be added without its description.
_TABLE: tuple[tuple[str, PPOConfig, str], ...] = (
    ("seed", SEED, "the notebook's settings, exactly"),
    ("fast", FAST, "tuned for the least wall-clock to a solved lander on one core"),
    ("fastest", FASTEST, "the fast preset's learning on both cores (workers=2): the quickest to land on an idle "
                         "machine"),
    ("best", BEST, "the best final lander at its 1M-step budget (found by the lab's seed-robust search; both cores)"),
    ("pendulum", PENDULUM, "a quick continuous-control demo"),
    ("cartpole", CARTPOLE, "a discrete-action demo"),
    ("halfcheetah", HALFCHEETAH, "MuJoCo HalfCheetah-v5, RL Zoo's tuned settings (1M steps)"),
    ("hopper", HOPPER, "MuJoCo Hopper-v5, CleanRL's settings: hops where RL Zoo's stand still (1M steps)"),
    ("bipedalwalker", BIPEDALWALKER, "BipedalWalker-v3, RL Zoo's settings (32 envs, 5M steps)"),
    ("cartpole_novel", CARTPOLE_NOVEL, "CartPole without its velocities: an LSTM policy remembers them (stops when "
                                       "solved)"),
    ("pendulum_novel", PENDULUM_NOVEL, "Pendulum without its angular velocity, an LSTM policy (100k steps)"),
    ("lander_novel", LANDER_NOVEL, "LunarLanderContinuous without its velocities, an LSTM policy (RL Zoo's NoVel "
                                   "settings)"),
    ("atari", ATARI, "Atari from pixels, after CleanRL's ppo_atari.py (a CNN: slow on a CPU)"),
    ("carracing", CARRACING, "CarRacing-v3 from pixels, after RL Zoo (a CNN: slow on a CPU)"),
    ("minatar", MINATAR, "MinAtar's 10x10 Atari-like games (Breakout, SpaceInvaders, Asterix...), a small CNN: "
                         "minutes on a CPU"),
)
#: Every named preset. Treat as read-only; use :func:`get_preset` for a copy you may change.
PRESETS: dict[str, PPOConfig] = {name: config for name, config, _ in _TABLE}
#: What each preset is for, in one line.
PRESET_DESCRIPTIONS: dict[str, str] = {name: text for name, _, text in _TABLE}
#: The presets that train from pixels (a CNN on autograd: minutes per update budget, not seconds).
PIXEL_PRESETS = ("atari", "carracing")


def preset_names() -> list[str]:
    """Known preset names, in display order (the notebook's first)."""
    return list(PRESETS)


def get_preset(name: str) -> PPOConfig:
    """A fresh copy of preset ``name``; an unknown name raises ConfigError listing the known ones."""
    try:
        preset = PRESETS[name]
    except (KeyError, TypeError):
        raise ConfigError("preset", name, "one of " + ", ".join(repr(n) for n in PRESETS)) from None
    return dataclasses.replace(preset)
