"""The data contract: every TensorDict key that crosses a module boundary in fvla_rl.

Letters used project-wide in shapes:
    B batch, T time/frames, V camera views (2: index 0 = third-person ``base_camera``,
    index 1 = wrist ``hand_camera``), R image side (square views), N tokens, C tokenizer
    latent channels (48 for Wan2.2), D model width, H action-chunk horizon (16), A action dim,
    P proprio dim.

Per-step layout (TorchRL env output and one row of the episode store)::

    pixels        [V, 3, R, R] uint8     both camera views, channel-first
    proprio       [P] float32            robot qpos, qvel, then the task goal no camera shows (ManiSkill: 9+9+3)
    action        [A] float32            in the store's control mode (pd_ee_delta_pose: A = 7)
    task_id       [] int64               index into the store's ``tasks`` list
    episode       [] int64               store-unique episode id (the SliceSampler trajectory key)
    step          [] int64               0-based frame index within the episode
    ("next", done|terminated|truncated|success)  [1] bool ; ("next", reward) [1] float32
    language_instruction  str (NonTensorData, env output only; the store keeps instructions in metadata)
    privileged_state [S] float32         optional: the task's scene state (TCP, object and goal poses,
                                         S = 28, NaN past the task's fields); per-task layout in the
                                         store's metadata (fvla_rl.envs.privileged); absent in imported data
    step_count    [1] int64              env steps since the reset (RL's macro-step env, fvla_rl.envs.chunks;
                                         not stored): one macro-step ran ("next", step_count) - step_count steps
    episode_reward [1] float32           the undiscounted return since the reset (RL's macro-step env)

Clip batch (``fvla_rl.data.clips.ClipSampler``)::

    clip_pixels   [B, T, V, 3, R, R] uint8   frames t .. t+T-1 (after the frame-index strategy);
                                             past the episode end: its last frame repeated
    pixels        [B, V, 3, R, R] uint8      the current frame t (= clip_pixels[:, 0])
    proprio       [B, P]                     at frame t
    ("vla_action", "chunk")  [B, H, A]       actions t .. t+H-1, zero-padded past the episode end
    action_mask   [B, H] bool                False where padded (the opposite sense of TorchRL's action_is_pad)
    task_id       [B] ; episode [B] ; step [B]
    language_instruction  list[str] of length B (NonTensorStack)
    clip_tokens   [B, N, C]  and  recon_target [B, N_t, C]   (instead of pixels, from the latent cache)
    teacher_embedding [B, N_a, D]            (instead of clip_tokens, from the teacher-embedding cache:
                                             fvla_rl.data.teacher_cache, align teacher_cache=true)
    clip_mask     [B, T] bool                True at real frames of clip_pixels, False where padded
    store_index   [B] int64                  which store of a mixture the sample comes from (index into the
                                             stage's stores; fvla_rl.data.mixture); absent for one store.
                                             task_id / episode are ids within that store
    state_target  [B, 3F] float32            align's state_aux_weight only: the standardised privileged xyz of its
                                             F fields at frame t, NaN where the task has none
                                             (fvla_rl.data.state_targets; set by the stage, not the sampler)

Model graph keys (``fvla_rl.models``)::

    clip_tokens        [B, N, C]      tokenizer output for the clip, views concatenated view-major
    recon_target       [B, N_t, C]    tokenizer latent of the reconstruction target frame (V_t)
    visual_embedding   [B, N/2, D]    V_f, visual stream output
    joint_embedding    [B, N_m, D]    M_f, joint visuomotor embeddings (motor stream output)
    recon              [B, N_t, C]    V_r, reconstructed first-frame latent
    action_pred        [B, H, A]      predicted action chunk (OFT head, or flow sampler)
    teacher_embedding  [B, N_m, D]    M_f from the frozen teacher (alignment target)
    vlm_states         [B, L, D_vlm]  F_r, hidden states of the VLM's align_layer (the adapter reads it)
    vlm_mask           [B, L] bool    True at real prompt positions (not padding, not action queries)
    vlm_output         [B, L, D_vlm]  the VLM's last-layer hidden states (the flow head reads them)
    action_query_states [B, H, D_vlm] the H action-query tokens at the last layer (the OFT head reads them)
    adapted_embedding  [B, N_m, D]    F_a, adapter output aligned to teacher_embedding

Policy output (``fvla_rl.models.policy.FutureVLAPolicy``, TorchRL's VLA schema)::

    ("vla_action", "chunk")  [B, H, A]  the chunk in the env's action units (denormalised)
    action                   [B, A]     its first step (what a one-step env executes)

RL (``fvla_rl.models.stochastic.RLActor``; all in the head's normalised action space except the chunk)::

    action_sample      OFT [B, k, A]         the Gaussian sample of the k executed steps
                       flow [B, S+1, H, A]   the whole noisy denoising chain x_0 .. x_S (S = inference steps)
    action_log_prob    [B]                   its log-probability at collection, all k executed steps scored
                                             (ClipPPOLoss's default sample_log_prob key with tensordict's
                                             composite_lp_aggregate off); the learner replaces it by the sum of
                                             action_step_log_prob over the steps each macro-step ran
    action_step_log_prob [B, k]              the log-probability per executed chunk step (summed over A; flow:
                                             averaged over the S denoising steps; fvla_rl.models.stochastic)
    state_value        [B, 1]                the critic's value of the observation (TorchRL's default value key)
    ("vla_action", "chunk")  [B, k, A]       the executed chunk (sample's first k steps / x_S[:, :k]) in env units

RL batch (the `rl` stage: one row per Ray worker, one entry per macro-step = one executed chunk)::

    step_count, ("next", step_count)  [W, T, 1]   env steps since the reset; their difference is the steps run
    executed_steps            [W, T]        that difference, n in 1..k (fvla_rl.envs.chunks.executed_steps): the
                                            chunk steps the log-probabilities score
    ("next", reward)          [W, T, 1]     the chunk's discounted return sum_i gamma^i r_i (fvla_rl.envs.chunks)
    policy_version            [W, T]        the weight version that acted (stale batches are counted)
    state_value, ("next", state_value) [W, T, 1]   V(s_t), V(s_{t+1}) (learner, no grad)
    advantage, value_target   [W, T, 1]     macro-step GAE (fvla_rl.objectives.macro)
    ref_log_prob              [W, T]        the initial policy's log-prob of the action (KL anchor)

Names follow ``torchrl.data.vla.schema`` where a counterpart exists (``language_instruction``,
``("vla_action", "chunk")``). Not mapped, on purpose: ``pixels`` / ``proprio`` are the episode store's
on-disk column names and the env's outputs (TorchRL's VLA components take their keys as arguments, so
the policy passes these); ``action_mask`` keeps fvla_rl's one mask sense (True = valid, as ``vlm_mask``
and ``clip_mask``) instead of ``action_is_pad``.
"""

# --- per-step / store
PIXELS = "pixels"
PROPRIO = "proprio"
ACTION = "action"
TASK_ID = "task_id"
EPISODE = "episode"
STEP = "step"
INSTRUCTION = "language_instruction"  # torchrl.data.vla.schema.INSTRUCTION_KEY (tests/test_keys.py)
NEXT = "next"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
REWARD = "reward"
SUCCESS = "success"
PRIVILEGED_STATE = "privileged_state"
STEP_COUNT = "step_count"  # env steps since the reset (TorchRL StepCounter; the RL macro-step env)
EPISODE_REWARD = "episode_reward"  # the undiscounted return since the reset (TorchRL RewardSum; the RL macro-step env)

# --- clip batch
CLIP_PIXELS = "clip_pixels"
ACTION_CHUNK = (
    "vla_action",
    "chunk",
)  # torchrl.data.vla.schema.ACTION_CHUNK_KEY (not imported: torchrl.data pulls in Ray)
ACTION_MASK = "action_mask"
CLIP_TOKENS = "clip_tokens"
RECON_TARGET = "recon_target"
CLIP_MASK = "clip_mask"
STORE_INDEX = "store_index"
STATE_TARGET = "state_target"  # [B, 3F]: standardised privileged positions an auxiliary head predicts (align)

# --- model graphs
VISUAL_EMBEDDING = "visual_embedding"
JOINT_EMBEDDING = "joint_embedding"
RECON = "recon"
ACTION_PRED = "action_pred"
TEACHER_EMBEDDING = "teacher_embedding"
VLM_STATES = "vlm_states"
ADAPTED_EMBEDDING = "adapted_embedding"
VLM_MASK = "vlm_mask"
VLM_OUTPUT = "vlm_output"
ACTION_QUERY_STATES = "action_query_states"
ACTION_SAMPLE = "action_sample"
SAMPLE_LOG_PROB = "action_log_prob"  # torchrl ClipPPOLoss default (composite_lp_aggregate() False)
STEP_LOG_PROB = "action_step_log_prob"  # [B, k]: per executed chunk step, so a cut macro-step scores only its steps
STATE_VALUE = "state_value"  # torchrl ClipPPOLoss / GAE default value key

# --- RL learner (fvla_rl.objectives.ppo, the `rl` stage)
ADVANTAGE = "advantage"  # TorchRL's default names in ClipPPOLoss
VALUE_TARGET = "value_target"
REF_LOG_PROB = "ref_log_prob"
EXECUTED_STEPS = "executed_steps"  # [W, T] env steps each macro-step ran (1..k)
POLICY_VERSION = "policy_version"  # torchrl.envs.transforms.PolicyVersion's key (collector track_policy_version)

VIEWS = ("base_camera", "hand_camera")
"""Camera order along the V axis everywhere in fvla_rl."""
