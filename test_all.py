"""The test suite: every part of the project checked against independent oracles.

Oracles: the official trifinger_simulation functions and platform, the paper's equations
written out here, hand-computed cases. Run: python -m pytest -q -n 2 test_all.py (every test in two
processes, pytest-xdist, as the README's test command does; without -n 2 they run one at a time); add
-m "not slow" to skip the tests marked `slow`, those that start subprocesses, torchrun,
multiprocessing workers or learning runs.

Sections follow the README: env.py, her.py, ddpg.py, kt.py, train.py, evaluate.py, then the README
itself. Tests are named test_<module>_<behaviour>.

Index: each equation of the paper and each README claim -> the tests that check it.

Equations (paper)
  Eq. 1 RRC 2021 cost per 1 kHz step (move_cube_on_trajectory.evaluate_state)
    -> test_env_rrc_scores_equal_official_evaluate_state,
       test_env_rrc_zero_torque_prefix_equals_official_scorer_platform,
       test_evaluate_pure_cost_on_full_schedule_equals_official,
       test_evaluate_score_of_scripted_episode_equals_official_evaluate_state
  Eq. 2 Pro score: position and orientation deviations, RRC 2020 level-4 score
    -> test_env_rrc_scores_equal_official_evaluate_state[pro],
       test_env_pose_every_step_equals_official_1000_fps_camera, test_evaluate_table4_on_fake_runs
  Eq. 3 r_xy (2 cm) and Eq. 4 r_z (a = 20 below the goal, a/2 above)
    -> test_env_paper_position_reward_hand_cases, test_env_rewards_match_equations_on_batches
  Eq. 5 r_ori (0.384 rad; q and -q the same rotation)
    -> test_env_orientation_reward_21_vs_23_degrees_and_quat_sign,
       test_env_rewards_match_equations_on_batches
  Eq. 6 r_dis
    -> test_env_rewards_match_equations_on_batches

env.py
  bit-identical to TriFingerPlatform(camera_delay_steps=0) at every agent step, across resets
    -> test_env_bit_identical_to_official_platform_across_exact_reset,
       test_env_negative_control_float64_torques_diverge, test_env_render_marker_does_not_change_physics
  RRC episodes start at INITIAL_CUBE_POSITION, as the official scorer (negative control: float32 z)
    -> test_env_rrc_zero_torque_prefix_equals_official_scorer_platform
  exact cube pose held at 10 fps (pose_every_step: every step)
    -> test_env_success_on_goal_and_observation_layout,
       test_env_pose_every_step_equals_official_1000_fps_camera
  RRC 2021 goal schedule t = 0, 30000, 40000, ..., 110000 (or every goal_duration steps)
    -> test_env_rrc_trajectory_schedule_and_goals, test_env_uniform_goal_duration_schedule
  90 steps per episode, a new goal every 30; info (is_success, xy_success, errors, time_index)
    -> test_env_goal_schedule_info_and_time_index, test_env_success_on_goal_and_observation_layout
  HER keeps z (position) / relabels xy + quaternion (pro); goal_window; reward_bounds
    -> test_env_relabel_mask_window_and_bounds
  domain randomization: dynamics per episode, noise per step, in the policy input only
    -> test_env_domain_randomization_noise_only_in_policy_input
  reset(seed=s) gives the fresh env's episode whatever ran before (world rebuilt; no visual shapes
  without rendering, same physics); reset_mode='inplace' keeps contact caches (negative control)
    -> test_env_reset_seed_gives_the_fresh_env_episode_whatever_ran_before,
       test_env_negative_control_inplace_reset_carries_the_previous_episode,
       test_env_gymnasium_make_after_check_env_equals_a_fresh_env_make,
       test_env_render_without_visual_shapes_says_how_to_get_them
  reset_mode='inplace': the same physics model as a fresh world
    -> test_env_inplace_reset_restores_start_state_same_physics
  a Gymnasium env; bad actions and settings are refused in one sentence
    -> test_env_check_env_both_tasks_and_reset_modes, test_env_bad_actions_and_settings_raise,
       test_env_bad_physics_and_robot_values_give_one_sentence
  fast physics keeps masses, inertias, friction and joints
    -> test_env_fast_masses_inertias_and_joints_equal_official
  fast hulls: 24-32 of the link's own vertices, inside the official hull, shrink within budget
    -> test_env_fast_hulls_within_budget_and_inside_official_hulls
  fast containment ring holds the cube
    -> test_env_fast_cube_pushed_at_wall_stays_in_arena
  robot="rrc2021": the 2021 fingertip inertials, nothing else
    -> test_env_rrc2021_tip_masses
  start_yaw_walk: the authors' start yaw z_k = z_(k-1) + N(0, 1), yaw = 2 atan(z_k); default fresh
    -> test_env_start_yaw_walk_is_the_authors_random_walk_and_the_default_is_fresh
  info['lifted']: the held cube pose above LIFT_HEIGHT
    -> test_env_lifted_flag_from_a_dropped_cube
  lowest_corner_height: the lowest of the cube's 8 corners
    -> test_env_lowest_corner_height_is_the_lowest_of_the_eight_corners
  info['airborne']: lowest corner above AIRBORNE_CLEARANCE (a cube tipped onto a corner is not)
    -> test_env_airborne_flag_counts_a_cube_off_the_floor_not_one_tipped_onto_a_corner
  gymnasium.make(id, **settings) for both tasks: passes check_env, no TimeLimit (the env truncates)
    -> test_env_gymnasium_make_passes_check_env_for_both_ids
  gymnasium.make gives env.make's observations, rewards and infos (seed, actions; both physics)
    -> test_env_gymnasium_make_episode_equals_env_make
  the wrappers of gymnasium.make keep compute_reward (and relabel_mask, goal_window, reward_bounds)
    -> test_env_gymnasium_wrappers_keep_compute_reward
  a bad keyword or value of gymnasium.make gives env.make's one sentence; a second import warns nothing
    -> test_env_gymnasium_make_bad_settings_give_the_env_make_error,
       test_env_second_import_registers_once_without_warning
  render(): two views and a caption (score so far = the sum of info['rrc_score']), physics unchanged;
  save_video: GIF, MP4, and a PNG still of 4 frames spread evenly to the end
    -> test_env_render_marker_does_not_change_physics, test_env_save_video_gif_mp4_and_still_frames
  the Pro marker's faces carry the cube_v2 face colours: a cube at its goal pose shows the marker's
  colour on every visible face, turned 90 deg it does not; the caption's angle is info['ori_error']
    -> test_env_pro_marker_faces_show_the_goal_orientation,
       test_env_pro_caption_shows_info_ori_error_and_the_reached_pose
  tilt_angle (what no turn about the vertical removes) against a brute-force yaw search and the angle
  between the two frames' up directions; random goals vs an upright cube average 90 deg
    -> test_env_tilt_angle_hand_made_rotations_and_oracles

her.py
  HER future strategy within goal windows (T_end = window * ceil((t+1)/window))
    -> test_her_future_goal_from_own_window_only, test_her_window_not_dividing_T_is_capped_at_T
  only the relabel_mask components are replaced (position task: z kept)
    -> test_her_z_never_changes_with_xy_mask
  future_p = 1 - 1/(1 + replay_k) = 0.8 of the samples relabelled
    -> test_her_relabel_fraction_is_future_p
  g_{t+1} := g_t; rewards recomputed in one reward_fn call
    -> test_her_g_next_is_g_and_rewards_recomputed_in_one_call,
       test_her_relabelled_next_step_goal_gives_zero_reward
  future_p = 0 is "without HER"
    -> test_her_future_p_zero_relabels_nothing
  envs without relabel_mask / goal_window: every component, whole episode
    -> test_her_generic_env_relabels_all_within_whole_episode
  whole episodes stored; once full, a random slot is overwritten
    -> test_her_buffer_store_sample_and_random_overwrite
  sampling reads only the sampled rows
    -> test_her_sampling_never_copies_the_buffer
  replay buffers survive --resume (chunks, snapshots, whole files only; foreign buffers refused)
    -> test_her_buffer_on_disk_equals_the_buffer_at_each_epoch,
       test_her_killed_save_never_leaves_a_loadable_half_chunk,
       test_her_buffer_of_another_shape_or_task_is_refused,
       test_train_sigterm_mid_epoch_stops_cleanly_and_resume_keeps_the_buffer
  a damaged buffer file is skipped in one sentence, the rest kept; a failed save leaves no file
    -> test_her_damaged_buffer_file_is_skipped_and_the_rest_restored,
       test_her_nothing_readable_refills_and_says_so,
       test_her_failed_save_leaves_no_file_and_the_next_save_writes_the_episodes

ddpg.py
  normalizers: clip 200, clip 5, std floor 0.01, count starting at 1
    -> test_ddpg_normalizer_matches_numpy_reference_math
  actor 0.397 tanh(MLP), critic MLP([o, g, a/0.397]), 3 x 256 ReLU, Appendix A hyperparameters
    -> test_ddpg_networks_are_the_paper_architecture
  target y clamped to reward_bounds / (1 - gamma); losses; actor step before critic step; polyak
    -> test_ddpg_update_losses_target_clamp_and_step_order
  exploration: Gaussian 0.2 x max_action, then a uniform random action with probability 0.3
    -> test_ddpg_act_exploration_rules
  checkpoints: atomic, torch.load(weights_only=True), one-sentence ddpg.UsageError; Policy
    -> test_ddpg_checkpoint_round_trip_and_policy, test_ddpg_corrupted_checkpoints_raise_usage_error
  DDPG + HER learns a sparse-reward goal task; the same budget without HER does not
    -> test_ddpg_learns_point_mass_with_her, test_ddpg_same_budget_without_her_stays_far_below
  workers start and stay identical (sync params or grads); normalizer statistics merged
    -> test_ddpg_two_workers_stay_identical_with_params_and_grads_sync,
       test_train_two_workers_identical_and_files, test_train_torchrun_grads_sync_identical

kt.py
  widened first layer: an ACTOR-CRITIC / ACTOR student acts exactly as the teacher at step 0
    -> test_kt_widen_first_layer_zero_columns_keep_output, test_kt_actor_critic_student_starts_as_teacher,
       test_kt_cli_reports_zero_difference_for_transfer_modes
  ACTOR keeps a fresh critic; SCRATCH shares nothing
    -> test_kt_actor_mode_keeps_fresh_critic, test_kt_scratch_shares_nothing
  COLLECT: the teacher drives with g[:3]; the p_teacher schedule; 5 % of teacher episodes greedy
    -> test_kt_collect_teacher_drives_with_g_xyz_and_student_stays_fresh,
       test_kt_teacher_probability_follows_reference_schedule,
       test_kt_teacher_episode_share_matches_schedule
  the teacher's full normalizer state carried (or discarded, as the reference code)
    -> test_kt_actor_critic_student_starts_as_teacher, test_kt_discard_normalizer_is_reference_behaviour
  "increase action noise early": 0.3 / 0.4 -> 0.2 / 0.3 over 50 epochs, every KT mode
    -> test_kt_exploration_noise_decays_over_50_epochs_in_every_mode,
       test_train_real_envs_position_then_pro_collect
  a teacher of the wrong task or shape is refused in one sentence
    -> test_kt_refuses_mismatched_or_wrong_task_teacher
  the scripted lift-and-carry teacher (--teacher scripted): pinocchio FK and gravity of the env's
  robot; lifts and holds from seeded starts on both physics; reaches a 3-D goal; a policy's interface,
  a Pro goal refused; COLLECT on the position task stores its episodes, and resumes
    -> test_kt_scripted_fk_equals_env_tip_positions, test_kt_scripted_lifts_and_holds_on_both_physics,
       test_kt_scripted_reaches_a_3d_goal_within_2_cm,
       test_kt_scripted_acts_like_a_policy_and_refuses_a_pro_goal,
       test_kt_scripted_collect_on_position_task_stores_teacher_episodes_and_resumes

train.py
  N workers (seed + rank); progress.csv, config.json, checkpoint.pt, best.pt; both tasks
    -> test_train_two_workers_identical_and_files, test_train_real_envs_position_then_pro_collect
  --resume continues (optimizers, normalizers, epochs); progress.csv gains new columns
    -> test_train_resume_continues, test_train_progress_csv_gains_columns_on_resume
  SIGTERM stops cleanly at the next cycle, and SIGINT even when started with SIGINT ignored
  (`nohup ... &` from a script); --hours stops after the epoch that fits
    -> test_train_sigterm_mid_epoch_stops_cleanly_and_resume_keeps_the_buffer,
       test_train_sigint_stops_cleanly_when_started_with_sigint_ignored,
       test_train_hours_limit_stops_after_the_epoch_that_fits
  a worker that raises, dies, hangs or gets a NaN loss stops the run, named
    -> test_train_worker_raising_stops_run, test_train_failing_worker_stops_run_naming_the_cause
  bad flags and unreadable checkpoints exit 2 with one sentence
    -> test_train_bad_flag_exits_2_without_traceback, test_train_usage_errors_exit_2
  a damaged buffer chunk never blocks --resume; failed buffer saves warn, a failed checkpoint
  stops in one sentence; logs that are not a terminal have no carriage returns
    -> test_train_damaged_buffer_chunk_resumes_with_one_sentence_and_logs_have_no_carriage_returns,
       test_train_failed_writes_buffer_warns_and_goes_on_checkpoint_stops_in_one_sentence
  --refill-episodes: a lost buffer is refilled with exploration episodes before the first update
    -> test_train_refill_episodes_fill_a_lost_buffer_before_the_first_update
  lifted_any / lifted_last test metrics; --start-yaw-walk goes on after --resume
    -> test_train_rollout_lift_metrics_from_a_dropped_cube,
       test_train_rollout_reward_terms_are_eq_3_to_5_summed_over_the_episode,
       test_train_start_yaw_walk_goes_on_after_resume_and_progress_has_lift_columns
  presets, --quick, the shipped teacher of the KT quick presets
    -> test_train_presets_listed_and_quick_shrinks,
       test_train_kt_quick_presets_default_to_the_shipped_teacher

evaluate.py
  score = -sum of the official evaluate_state over the episode's 1 kHz steps
    -> test_evaluate_score_of_scripted_episode_equals_official_evaluate_state,
       test_evaluate_pure_cost_on_full_schedule_equals_official
  goals switch exactly at the RRC times; the progress bar counts agent steps
    -> test_evaluate_goal_schedule_changes_exactly_at_rrc_times
  the same --seed gives the same trajectories (also in parallel)
    -> test_evaluate_same_seed_same_trajectories
  --protocol train: training-type episodes, errors by hand, mean +- SE, both starts
    -> test_evaluate_train_protocol_errors_and_standard_errors_by_hand
  --protocol train --task pro: orientation success, orientation error (deg), pose success; paired
    -> test_evaluate_pro_screen_measures_of_hand_made_steps,
       test_evaluate_pro_screen_orientation_of_a_cube_left_alone,
       test_evaluate_paired_pro_screen_orientation_lower_is_better
  --stuck: 7 random actions after 50 steps more than 4 cm off in xy
    -> test_evaluate_stuck_heuristic_takes_7_random_steps_after_50_fails
  RRC episodes count goal segments that end within 2 cm (Pro: and within 22 deg, and both) and drops
    -> test_evaluate_goal_segments_reached_and_drops_hand_counted
  tables and figures beside the paper's; commands for missing runs; --curve
    -> test_evaluate_table_and_figure_on_fake_runs, test_evaluate_table4_on_fake_runs,
       test_evaluate_learning_curve_panels_from_progress,
       test_evaluate_compare_curves_two_runs_per_agent_and_trend
  the KT teacher: the one the KT runs used, else the shipped policy, else runs/position-s123
    -> test_evaluate_kt_teacher_is_the_runs_then_shipped_then_position_run
  Table 4's TEACHER column: evaluated once into a file beside the teacher (pretrained/), then read;
  ACTOR-CRITIC's kept epoch 25 as a sixth column from its eval-e25-official.json (in ..._on_fake_runs)
    -> test_evaluate_table4_teacher_column_is_computed_once_into_a_file_beside_it
  the KT figure: reward panels on one epoch axis; the paper's four claims judged holds / does not /
  within noise over the epochs all four runs have
    -> test_evaluate_kt_figure_reward_panels_and_claim_verdicts
  the paper's numbers (paper_data.json) agree across its tables (each Avg row is its column's mean)
    -> test_evaluate_paper_numbers_agree_across_tables
  a bad checkpoint or one of the other task exits 2 in one sentence; --position-goal-only
    -> test_evaluate_bad_checkpoint_exits_2_with_one_sentence
  python evaluate.py with no argument evaluates the shipped policy and writes a video
    -> test_evaluate_no_argument_default_writes_a_video
  --video-episode K records episode K of the evaluation, not episode 1
    -> test_evaluate_video_episode_records_that_episode
  the checkpoint is read once: a file replaced during an evaluation changes nothing; every result
  JSON names its policy (path, sha256, epoch, env steps); --paired names both and checks the starts
    -> test_evaluate_reads_the_checkpoint_once_whatever_happens_to_the_file,
       test_evaluate_paired_differences_by_hand

README
  every command it shows names existing paths and parses
    -> test_readme_every_command_names_existing_paths_and_parses
  our commands print no third-party import banners (pybullet build time, gym's notice)
    -> test_readme_commands_print_no_third_party_banners
  .ci/run runs the README's two set-up commands and installs nothing else; the test command's tools
  are pinned in requirements.txt
    -> test_ci_runs_the_readme_set_up_commands_and_installs_nothing_else
"""

import copy
import csv
import hashlib
import importlib.util
import io
import json
import math
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
import warnings
from contextlib import redirect_stdout
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pybullet
import pytest
import scipy.stats
import torch
import torch.multiprocessing as mp
from gymnasium.utils.env_checker import check_env
from scipy.spatial.transform import Rotation

import ddpg
import env
import evaluate
import her
import kt
import train

torch.set_num_threads(1)  # torch on one thread in the test process


# ================================================================================================
# env.py: the cube tasks on the official simulator (issue 2)
# ================================================================================================
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # trifinger_simulation imports the deprecated gym
    from trifinger_simulation import TriFingerPlatform
    from trifinger_simulation.tasks import move_cube
    from trifinger_simulation.tasks import move_cube_on_trajectory as mct


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def _env_ref_run(cube_pose, actions, trajectory=None, task="position", step_size=50, camera_fps=10):
    """The official TriFingerPlatform(camera_delay_steps=0) driven like the reference env: one
    zero-torque step, then each action appended step_size times. Per agent step it returns the
    robot observation (q, dq, torque), the camera pose, the true cube pose, and (if a trajectory
    is given) the per-agent-step sums of the official per-1 kHz-step costs."""
    pl = TriFingerPlatform(initial_object_pose=move_cube.Pose(*cube_pose), camera_delay_steps=0)
    pl.camera_rate_fps = camera_fps
    t = pl.append_desired_action(pl.Action(torque=np.zeros(9, dtype=np.float32)))
    rows, scores = [], []

    def record(t):
        ro = pl.get_robot_observation(t)
        cam = pl.get_camera_observation(t).filtered_object_pose
        true_pos, true_orn = pl.cube.get_state()
        rows.append(np.concatenate([ro.position, ro.velocity, ro.torque, cam.position, cam.orientation,
                                    true_pos, true_orn]))

    record(t)
    for a in actions:
        sc = {"rrc_score": 0.0, "rrc2020_score": 0.0, "pos_dev": 0.0, "ori_dev": 0.0}
        for _ in range(step_size):
            t = pl.append_desired_action(pl.Action(torque=a))
            if trajectory is not None:
                cam = pl.get_camera_observation(t).filtered_object_pose
                sc["rrc_score"] -= mct.evaluate_state(trajectory, t, cam.position)
                if task == "pro":
                    goal = mct.get_active_goal(trajectory, t)
                    gpose = move_cube.Pose(goal[:3], goal[3:])
                    apose = move_cube.Pose(cam.position, cam.orientation)
                    sc["rrc2020_score"] -= move_cube.evaluate_state(gpose, apose, 4)
                    sc["pos_dev"] += np.linalg.norm(goal[:3] - cam.position)
                    sc["ori_dev"] += (Rotation.from_quat(goal[3:]).inv()
                                      * Rotation.from_quat(cam.orientation)).magnitude()
        record(t)
        scores.append(sc)
    return np.array(rows), scores


def _env_our_run(e, actions, seed, options=None):
    """Same quantities from our env (robot state of the observation, held pose, true pose)."""
    obs, _ = e.reset(seed=seed, options=options)
    rows, infos = [], []

    def record(o):
        q, dq, tau = e.robot_state()
        true_pos, true_orn = e.cube_state()
        rows.append(np.concatenate([q, dq, tau, o["observation"][27:34], true_pos, true_orn]))

    record(obs)
    for a in actions:
        obs, _, _, _, info = e.step(a)
        record(obs)
        infos.append(info)
    return np.array(rows), infos


def _env_actions(seed, n):
    return np.random.default_rng(seed).uniform(-0.397, 0.397, (n, 9)).astype(np.float32)


# the paper's rewards, written out independently of env.py (Eq. 3-6)
def _env_r_xy(ag, g, thr=0.02):
    return -1.0 if math.dist(ag[:2], g[:2]) > thr else 0.0


def _env_r_z(ag, g, a=20.0):
    dz = g[2] - ag[2]
    return -a * abs(dz) if g[2] > ag[2] else -(a / 2) * abs(dz)


def _env_angle(q1, q2):
    return (Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()


# ------------------------------------------------------------------------------------------------
# same physics as the official platform
# ------------------------------------------------------------------------------------------------


def test_env_bit_identical_to_official_platform_across_exact_reset():
    e = env.make("position", reset_mode="exact")
    moved = 0.0
    for ep, seed in enumerate([1, 7]):
        acts = _env_actions(100 + ep, 40)
        ours, _ = _env_our_run(e, acts, seed)
        ref, _ = _env_ref_run(e.unwrapped.initial_cube_pose, acts)
        # joint q, dq, applied torque, camera pose and the true cube pose at every agent step
        assert np.array_equal(ours, ref), (f"episode {ep}: first diff at step "
                                           f"{np.argmax(np.any(ours != ref, 1))}")
        moved = max(moved, np.abs(ref[:, 27:30] - ref[0, 27:30]).max())
    assert moved > 0.01  # the fingers pushed the cube: contacts were exercised
    # the inplace mode starts from the same freshly built world: its first episode is identical too
    acts = _env_actions(100, 40)
    first, _ = _env_our_run(env.make("position", reset_mode="inplace"), acts, 1)
    assert np.array_equal(first, _env_ref_run(_env_pose_of(1), acts)[0])


def _env_pose_of(seed):
    e = env.make("position", reset_mode="exact")
    e.reset(seed=seed)
    pose = e.unwrapped.initial_cube_pose
    e.close()
    return pose


def test_env_negative_control_float64_torques_diverge(monkeypatch):
    acts = _env_actions(100, 40)
    pose = _env_pose_of(1)
    ref, _ = _env_ref_run(pose, acts)
    # the same loop with the damping computed and applied in float64 instead of SimFinger's float32
    advance = env.CubeTrajectoryEnv._advance
    monkeypatch.setattr(env.CubeTrajectoryEnv, "_advance",
                        lambda self, tau0, n: advance(self, tau0.astype(np.float64), n))
    ours, _ = _env_our_run(env.make("position", reset_mode="exact"), acts, 1)
    assert not np.array_equal(ours, ref)


@pytest.mark.parametrize("physics", ["official", "fast"])
def test_env_render_marker_does_not_change_physics(physics):
    """render() (two views, goal wire cube, the side view without the wall) leaves the physics as an
    env that never renders; it restores the wall's colour; its caption's score is the sum of the
    steps' info['rrc_score']."""
    acts = _env_actions(3, 6)
    a, b = (env.make("pro", reset_mode="exact", physics=physics) for _ in range(2))
    a.reset(seed=5)
    b.reset(seed=5)
    score = 0.0
    for act in acts:
        img = a.render()
        a.step(act)
        score += b.step(act)[4]["rrc_score"]
        assert np.array_equal(a.cube_state()[0], b.cube_state()[0])
        assert np.array_equal(a.robot_state()[0], b.robot_state()[0])
    (w, h), u = env.VIEW_SIZE, a.unwrapped
    assert img.shape == (h + env.CAPTION_HEIGHT, 2 * w, 3) and img.dtype == np.uint8
    assert img[:h, :w].std() > 5 and img[:h, w:].std() > 5 and not np.array_equal(img[:h, :w], img[:h, w:])
    caption = img[h:]
    assert caption.max() > 200 and np.median(caption) < 40  # light text on a dark bar
    wall = pybullet.getVisualShapeData(u._wall, physicsClientId=u._cid)[0][7]
    assert np.allclose(wall, env.CONTAINMENT_RGBA) and u._score == score


def _env_marker_face_checks(e):
    """For each view of e.render() and each face of the Pro goal marker that faces its camera: (the
    colour pybullet holds for the marker's patch on that face, the cube_v2 face colour nearest in
    chromaticity to the rendered pixels (median of 3 x 3) where the cube's face centre in that
    direction projects, were the cube at the goal). The camera is rebuilt from env.RENDER_VIEWS; the
    patch's direction is its link's world position (pybullet forward kinematics) from the goal's."""
    u, frame = e.unwrapped, e.render()
    (w, h), cid = env.VIEW_SIZE, u._cid
    colours = np.array(list(env.cube_face_colours().values()), dtype=float)
    chroma = (colours + 1) / (colours + 1).sum(axis=1, keepdims=True)
    goal, out = u._active_goal(max(u._t, 0)), []
    shapes = pybullet.getVisualShapeData(u._marker, physicsClientId=cid)
    for v, (target, distance, yaw, pitch, fov) in enumerate(env.RENDER_VIEWS.values()):
        view = np.array(pybullet.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0.0, 2))
        view = view.reshape(4, 4).T
        proj = np.array(pybullet.computeProjectionMatrixFOV(fov, w / h, 0.01, 2.0)).reshape(4, 4).T
        camera = -view[:3, :3].T @ view[:3, 3]
        for i in range(pybullet.getNumJoints(u._marker, physicsClientId=cid)):
            link = pybullet.getLinkState(u._marker, i, computeForwardKinematics=True, physicsClientId=cid)
            normal = np.array(link[4]) - goal[:3]
            normal /= np.linalg.norm(normal)
            face = goal[:3] + normal * env.CUBE_WIDTH / 2
            if normal @ (camera - face) < 0.3 * np.linalg.norm(camera - face):
                continue  # a face turned away from (or nearly edge-on to) this camera
            clip = proj @ view @ np.r_[face, 1.0]
            x, y = int((clip[0] / clip[3] + 1) / 2 * w), int((1 - clip[1] / clip[3]) / 2 * h)
            px = np.median(frame[y - 1:y + 2, v * w + x - 1:v * w + x + 2].reshape(-1, 3), axis=0) + 1
            nearest = colours[np.argmin(np.linalg.norm(chroma - px / px.sum(), axis=1))]
            rgba = next(d[7] for d in shapes if d[1] == i)
            out.append((tuple(round(c * 255) for c in rgba[:3]), tuple(int(c) for c in nearest)))
    return out


def test_env_pro_marker_faces_show_the_goal_orientation():
    """The Pro goal marker carries, on each face, the colour of the cube face that belongs there. With
    the cube placed exactly at a goal pose that is not the identity (reset's cube_pose option), every
    visible face centre of the cube renders in the colour the marker gives that face (4 faces over
    the two views, for each of two goals); with the cube turned 90 deg about any one of its axes, at
    least one visible face differs (the negative control). With the cube away from the goal, the
    marker's own patches render in their colours. The six colours are the official cube_v2 texture's,
    read at each face's texture coordinates: the cube at the RRC start (identity) shows its +z colour
    from above. The position task's marker keeps its bare wire cube (no patches)."""
    e = env.make("pro", mode="rrc", physics="fast")
    for angles in ([30, 20, 50], [-70, 10, 140]):
        turn = Rotation.from_euler("xyz", angles, degrees=True)
        goal = np.r_[0.02, -0.03, 0.07, turn.as_quat()]
        e.reset(seed=0, options={"trajectory": [(0, goal)], "cube_pose": (goal[:3], goal[3:])})
        checks = _env_marker_face_checks(e)
        assert len(checks) >= 4 and all(marker == seen for marker, seen in checks), checks
        for axis in "xyz":
            turned = (turn * Rotation.from_euler(axis, 90, degrees=True)).as_quat()
            e.reset(seed=0, options={"trajectory": [(0, goal)], "cube_pose": (goal[:3], turned)})
            assert not all(marker == seen for marker, seen in _env_marker_face_checks(e)), axis
        e.reset(seed=0, options={"trajectory": [(0, goal)], "cube_pose": ((0.0, 0.08, 0.0325), (0, 0, 0, 1))})
        checks = _env_marker_face_checks(e)
        assert len(checks) >= 4 and all(marker == seen for marker, seen in checks), checks
    assert len(env.cube_face_colours()) == 6 and len(set(env.cube_face_colours().values())) == 6
    e.reset(seed=0)
    (w, h), top = env.VIEW_SIZE, np.array(env.cube_face_colours()[(0, 0, 1)], dtype=float) + 1
    view = np.array(pybullet.computeViewMatrixFromYawPitchRoll(*env.RENDER_VIEWS["above"][:4], 0.0, 2))
    proj = np.array(pybullet.computeProjectionMatrixFOV(env.RENDER_VIEWS["above"][4], w / h, 0.01, 2.0))
    clip = proj.reshape(4, 4).T @ view.reshape(4, 4).T @ np.r_[0.0, 0.0, env.CUBE_WIDTH, 1.0]
    x, y = int((clip[0] / clip[3] + 1) / 2 * w), int((1 - clip[1] / clip[3]) / 2 * h)
    px = e.render()[y, x].astype(float) + 1
    assert np.linalg.norm(px / px.sum() - top / top.sum()) < 0.05
    position = env.make("position", physics="fast")
    position.reset(seed=0)
    position.render()
    assert pybullet.getNumJoints(position.unwrapped._marker, physicsClientId=position.unwrapped._cid) == 0


def test_env_pro_caption_shows_info_ori_error_and_the_reached_pose():
    """The Pro caption's orientation error is info['ori_error'] of the step just taken (in degrees, as
    printed), and its distance info['pos_error'], at every step but the one where the goal changes
    (there: the angle to the new goal, the env's quat_angle of the observed pose); POSE_REACHED shows
    exactly when info['is_success'], in POSED_RGB: a cube placed at its goal pose shows it, a cube
    away from it does not."""
    rng = np.random.default_rng(2)
    traj = [(0, env.sample_goal("pro", rng)), (200, env.sample_goal("pro", rng))]
    e = env.make("pro", mode="rrc", physics="fast")
    e.reset(seed=1, options={"trajectory": traj})
    for k, act in enumerate(_env_actions(5, 8)):
        info = e.step(act)[4]
        text, posed = e.unwrapped.caption()
        cm, deg = (float(x) for x in re.search(r"cube to goal\s+([\d.]+) cm,\s+([\d.]+) deg", text).groups())
        u = e.unwrapped
        if k == 3:  # the step after which goal 2 (t = 200) is active: the caption compares with it
            assert "goal 2 of 2" in text
            assert deg == round(math.degrees(env.quat_angle(traj[1][1][3:], u._held[3:])), 1)
        else:
            assert deg == round(math.degrees(info["ori_error"]), 1)
            assert cm == round(info["pos_error"] * 100, 1)
        assert posed == bool(info["is_success"]) == (env.POSE_REACHED in text)
    goal = traj[0][1]
    e.reset(seed=1, options={"trajectory": [(0, goal)], "cube_pose": (goal[:3], goal[3:])})
    text, posed = e.unwrapped.caption()
    assert posed and text.endswith(env.POSE_REACHED) and " 0.0 deg" in text
    bar = e.render()[env.VIEW_SIZE[1]:]
    assert np.any(np.all(bar == env.POSED_RGB, axis=-1))  # the text is drawn in the reached colour


def test_env_save_video_gif_mp4_and_still_frames(tmp_path):
    """save_video: a GIF of every frame at VIDEO_FPS (100 ms each), an MP4, and a PNG still of the
    frames at indices 10 (i + 1) // 4 - 1 = 1, 4, 6, 9 of 10, two a row, hand-computed."""
    import imageio.v2 as imageio

    frames = [np.full((8, 12, 3), 20 * k, np.uint8) for k in range(10)]
    assert env.save_video(frames, tmp_path / "a.gif") == "1 s"
    gif = imageio.mimread(tmp_path / "a.gif")
    assert len(gif) == 10 and [int(f[..., :3].mean()) for f in gif] == [20 * k for k in range(10)]
    assert env.save_video(frames, tmp_path / "a.mp4") == "1 s" and (tmp_path / "a.mp4").stat().st_size > 0
    assert env.save_video(frames, tmp_path / "a.png") == "a still at 0.1, 0.4, 0.6, 0.9 s"
    still = imageio.imread(tmp_path / "a.png")
    assert still.shape == (16, 24, 3)
    assert [still[y, x, 0] for y, x in ((0, 0), (0, 12), (8, 0), (8, 12))] == [20, 80, 120, 180]


# ------------------------------------------------------------------------------------------------
# RRC evaluation scores
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["position", "pro"])
def test_env_rrc_scores_equal_official_evaluate_state(task):
    rng = np.random.default_rng(11)
    g = [env.sample_goal(task, rng) for _ in range(4)]
    traj = [(0, g[0]), (75, g[1]), (130, g[2]), (200, g[3])]  # switches inside and at step ends
    e = env.make(task, mode="rrc", reset_mode="exact")
    acts = _env_actions(4, 6)
    ours, infos = _env_our_run(e, acts, 0, options={"trajectory": traj})
    # the official RRC 2021 start (python floats, as replay_action_log.py passes it)
    assert e.unwrapped.initial_cube_pose[0] == tuple(float(x) for x in mct.INITIAL_CUBE_POSITION)
    ref, ref_scores = _env_ref_run(e.unwrapped.initial_cube_pose, acts, traj, task)
    assert np.array_equal(ours, ref)
    keys = ["rrc_score"] + (["rrc2020_score", "pos_dev", "ori_dev"] if task == "pro" else [])
    for info, sc in zip(infos, ref_scores):
        for k in keys:
            assert info[k] == pytest.approx(sc[k], rel=1e-12, abs=1e-12), k
    assert e.unwrapped.max_steps * 50 == mct.EPISODE_LENGTH


def test_env_pose_every_step_equals_official_1000_fps_camera():
    rng = np.random.default_rng(12)
    traj = [(0, env.sample_goal("pro", rng)), (120, env.sample_goal("pro", rng))]
    e = env.make("pro", pose_every_step=True, reset_mode="exact", noisy_reset=False)
    acts = _env_actions(8, 4)
    ours, infos = _env_our_run(e, acts, 0, options={"trajectory": traj})
    ref, ref_scores = _env_ref_run(e.unwrapped.initial_cube_pose, acts, traj, "pro", camera_fps=1000)
    assert np.array_equal(ours, ref)
    for info, sc in zip(infos, ref_scores):
        for k in ("rrc_score", "rrc2020_score", "pos_dev", "ori_dev"):
            assert info[k] == pytest.approx(sc[k], rel=1e-12, abs=1e-12), k


def test_env_rrc_trajectory_schedule_and_goals():
    rng = np.random.default_rng(0)
    for task, dim in (("position", 3), ("pro", 7)):
        traj = env.sample_rrc_trajectory(task, rng)
        assert [t for t, _ in traj] == [0, 30000, 40000, 50000, 60000, 70000, 80000, 90000, 100000, 110000]
        for _, goal in traj:
            assert goal.shape == (dim,)
            move_cube.validate_goal(move_cube.Pose(goal[:3], goal[3:] if dim == 7 else [0, 0, 0, 1]))
            if dim == 7:
                assert goal[2] >= move_cube._cube_3d_radius
    e = env.make("pro", mode="rrc")
    obs, _ = e.reset(seed=2)
    assert np.array_equal(obs["desired_goal"], e.unwrapped.trajectory[0][1])
    assert np.allclose(obs["achieved_goal"][:3], mct.INITIAL_CUBE_POSITION)  # official start, no noise


# ------------------------------------------------------------------------------------------------
# rewards
# ------------------------------------------------------------------------------------------------


def test_env_paper_position_reward_hand_cases():
    e = env.make("position").unwrapped
    g = np.array([0.05, -0.03, 0.07])
    assert e.compute_reward(g, g, None) == 0.0  # exactly on the goal
    assert e.compute_reward(g + [0.019, 0, 0], g, None) == 0.0  # 1.9 cm off in xy
    assert e.compute_reward(g + [0.021, 0, 0], g, None) == -1.0  # 2.1 cm off in xy
    assert e.compute_reward(g - [0, 0, 0.01], g, None) == pytest.approx(-20 * 0.01)  # below: -a|dz|
    assert e.compute_reward(g + [0, 0, 0.01], g, None) == pytest.approx(-10 * 0.01)  # above: -a/2|dz|
    assert isinstance(e.compute_reward(g, g, None), float)


def test_env_rewards_match_equations_on_batches():
    rng = np.random.default_rng(3)
    n = 64
    g = np.stack([env.sample_goal("pro", rng) for _ in range(n)])
    ag = g.copy()
    ag[:, :3] += rng.normal(0, 0.02, (n, 3))
    ag[:, 3:] = (Rotation.from_quat(g[:, 3:]) * Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3)))).as_quat()
    for reward in ("paper", "xyz_z", "sparse", "dis"):
        for task, dim in (("position", 3), ("pro", 7)):
            e = env.make(task, reward=reward).unwrapped
            r = e.compute_reward(ag[:, :dim], g[:, :dim], None)
            assert r.shape == (n,)
            exp = []
            for a_, g_ in zip(ag, g):
                if reward in ("paper", "xyz_z"):
                    v = _env_r_xy(a_, g_) + _env_r_z(a_, g_)
                elif reward == "sparse":
                    v = -1.0 if math.dist(a_[:3], g_[:3]) > 0.02 else 0.0
                else:
                    v = -math.dist(a_[:3], g_[:3])  # Eq. 6
                if dim == 7:
                    v += -1.0 if _env_angle(g_[3:], a_[3:]) > 0.384 else 0.0  # Eq. 5
                exp.append(v)
            assert np.allclose(r, exp, rtol=0, atol=1e-12), (reward, task)
            lo, hi = e.reward_bounds
            assert np.all((r >= lo) & (r <= hi))
            # any leading shape, e.g. (B, T, G) from an episode buffer, and a single (G,) goal
            assert e.compute_reward(ag[:, :dim].reshape(8, 8, dim), g[:, :dim].reshape(8, 8, dim),
                                    None).shape == (8, 8)
            assert e.compute_reward(ag[0, :dim], g[0, :dim], None) == pytest.approx(exp[0])


def test_env_orientation_reward_21_vs_23_degrees_and_quat_sign():
    e = env.make("pro").unwrapped
    g = np.concatenate([[0.0, 0.0, 0.08], Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_quat()])
    for deg, expected in ((21, 0.0), (23, -1.0)):
        ag = g.copy()
        ag[3:] = (Rotation.from_quat(g[3:]) * Rotation.from_euler("y", deg, degrees=True)).as_quat()
        assert e.compute_reward(ag, g, None) == expected
        ag[3:] *= -1  # q and -q are the same rotation
        assert e.compute_reward(ag, g, None) == expected
    q = Rotation.random(50, random_state=1).as_quat()
    q2 = Rotation.random(50, random_state=2).as_quat()
    oracle = (Rotation.from_quat(q).inv() * Rotation.from_quat(q2)).magnitude()
    assert np.allclose(env.quat_angle(q, q2), oracle, rtol=0, atol=1e-9)


def _env_tilt_oracle(q_goal, q_actual):
    """The tilt as the angle between the directions that point up in the goal's and the cube's frames:
    arccos of the dot product of the bottom rows of their rotation matrices (scipy)."""
    up_g = Rotation.from_quat(q_goal).as_matrix()[..., 2, :]
    up_a = Rotation.from_quat(q_actual).as_matrix()[..., 2, :]
    return np.arccos(np.clip(np.sum(up_g * up_a, axis=-1), -1.0, 1.0))


def test_env_tilt_angle_hand_made_rotations_and_oracles():
    """env.tilt_angle, the part of the orientation error that no turn about the vertical removes. A
    cube at goal g turned 40 deg about the world's z axis: tilt 0, error 40; tilted 30 deg about the
    world's x axis: tilt 30, error 30; tilted 30 about x, then turned 50 about z: tilt 30, error above
    it. On random pairs it equals a brute-force minimum over 20,001 yaws (scipy) and the angle
    between the directions that point up in the two frames; the quaternions' signs do not matter. An
    upright cube against 20,000 uniformly random goals averages 90 deg of tilt (the angle of a random
    direction to the vertical, mean pi/2, SD 39 deg: SE 0.3 deg)."""
    g = Rotation.from_euler("xyz", [0.4, -1.1, 2.0])
    for world_turn, tilt, angle in (("z", 0, 40), ("x", 30, 30)):
        a = Rotation.from_euler(world_turn, angle, degrees=True) * g
        assert np.degrees(env.tilt_angle(g.as_quat(), a.as_quat())) == pytest.approx(tilt, abs=1e-6)
        assert np.degrees(env.quat_angle(g.as_quat(), a.as_quat())) == pytest.approx(angle, abs=1e-6)
    a = Rotation.from_euler("z", 50, degrees=True) * Rotation.from_euler("x", 30, degrees=True) * g
    assert np.degrees(env.tilt_angle(g.as_quat(), -a.as_quat())) == pytest.approx(30, abs=1e-6)
    assert np.degrees(env.quat_angle(g.as_quat(), a.as_quat())) > 30 + 10
    q = Rotation.random(40, random_state=3).as_quat()
    q2 = Rotation.random(40, random_state=4).as_quat()
    yaws = Rotation.from_euler("z", np.linspace(-np.pi, np.pi, 20001)[:, None])
    brute = [(Rotation.from_quat(q[i]).inv() * yaws * Rotation.from_quat(q2[i])).magnitude().min()
             for i in range(len(q))]
    assert np.allclose(env.tilt_angle(q, q2), brute, rtol=0, atol=1e-7)
    assert np.allclose(env.tilt_angle(q, q2), _env_tilt_oracle(q, q2), rtol=0, atol=1e-7)
    assert np.all(env.tilt_angle(q, q2) <= env.quat_angle(q, q2) + 1e-12)
    goals = Rotation.random(20000, random_state=5).as_quat()
    upright = Rotation.from_euler("z", np.random.default_rng(6).uniform(-np.pi, np.pi, (20000, 1))).as_quat()
    assert np.degrees(env.tilt_angle(goals, upright).mean()) == pytest.approx(90.0, abs=1.5)


def test_env_relabel_mask_window_and_bounds():
    pos, pro = env.make("position").unwrapped, env.make("pro").unwrapped
    assert pos.relabel_mask.tolist() == [True, True, False]
    assert pro.relabel_mask.tolist() == [True, True, False, True, True, True, True]
    for reward in ("xyz_z", "sparse", "dis"):
        assert env.make("position", reward=reward).unwrapped.relabel_mask.all()
        assert env.make("pro", reward=reward).unwrapped.relabel_mask.all()
    assert pos.goal_window == 30 and pos.task == "position" and pro.task == "pro"
    assert pos.reward_bounds == pytest.approx((-1 - 20 * 0.0675, 0.0))
    assert pro.reward_bounds == pytest.approx((-2 - 20 * 0.0675, 0.0))
    assert pos.settings.xy_threshold == 0.02 and pos.settings.ori_threshold == 0.384


# ------------------------------------------------------------------------------------------------
# episodes, goals, info, observation
# ------------------------------------------------------------------------------------------------


def test_env_goal_schedule_info_and_time_index():
    e = env.make("pro", episode_steps=6, steps_per_goal=2)
    obs, info = e.reset(seed=4)
    traj = e.unwrapped.trajectory
    assert [t for t, _ in traj] == [0, 100, 200] and info["time_index"] == 0
    for _, goal in traj:  # difficulty-4 goal space
        move_cube.validate_goal(move_cube.Pose(goal[:3], goal[3:]))
        assert goal[2] >= move_cube._cube_3d_radius
    for k in range(6):
        goal_before = obs["desired_goal"]
        assert np.array_equal(goal_before, traj[min(k // 2, 2)][1])
        obs, r, term, trunc, info = e.step(np.zeros(9, np.float32))
        ag = obs["achieved_goal"]
        assert info["time_index"] == 50 * (k + 1)
        assert r == e.unwrapped.compute_reward(ag, goal_before, None)  # reward vs the chosen-for goal
        assert info["pos_error"] == pytest.approx(np.linalg.norm(ag[:3] - goal_before[:3]))
        assert info["xy_error"] == pytest.approx(np.linalg.norm(ag[:2] - goal_before[:2]))
        assert info["xy_success"] == float(np.linalg.norm(ag[:2] - goal_before[:2]) <= 0.02)
        assert info["ori_error"] == pytest.approx(_env_angle(goal_before[3:], ag[3:]))
        ok = info["pos_error"] <= 0.02 and info["ori_error"] <= 0.384
        assert info["is_success"] == float(ok)
        assert not term and trunc == (k == 5)
    with pytest.raises(RuntimeError, match="reset"):
        e.step(np.zeros(9, np.float32))


def test_env_success_on_goal_and_observation_layout():
    # a goal exactly at the cube start: success from step one (cube rests, fingers far away)
    start = (np.array([0.01, 0.02, 0.0325]), np.array([0.0, 0.0, 0.0, 1.0]))
    e = env.make("position", episode_steps=4)
    traj = [(0, start[0].copy())]
    obs, _ = e.reset(seed=0, options={"trajectory": traj, "cube_pose": start})
    o = obs["observation"]
    assert o.shape == (41,) and np.array_equal(o[27:30], start[0]) and np.array_equal(o[34:], np.zeros(7))
    assert np.array_equal(o[:9], env.Q_INIT.astype(np.float64)) and np.array_equal(o[9:27], np.zeros(18))
    obs, r, _, _, info = e.step(np.zeros(9, np.float32))
    assert info["is_success"] == 1.0 and info["pos_error"] < 1e-3 and r == pytest.approx(0.0, abs=0.02)
    assert "ori_error" not in info  # no orientation goal in the position task
    # the held pose changes only on camera frames (t = 100, 200, ...) and the velocity features
    # keep the last non-zero change (the reference env's observation)
    e2 = env.make("position", episode_steps=6)
    obs, _ = e2.reset(seed=2)
    poses, vels = [obs["observation"][27:34]], [obs["observation"][34:]]
    for a in _env_actions(9, 6):
        obs, *_ = e2.step(a)
        poses.append(obs["observation"][27:34])
        vels.append(obs["observation"][34:])
    for k in range(1, 7):
        if k % 2 == 1:
            assert np.array_equal(poses[k], poses[k - 1]) and np.array_equal(vels[k], vels[k - 1])
        elif not np.array_equal(poses[k], poses[k - 1]):
            assert np.array_equal(vels[k], poses[k] - poses[k - 1])


def test_env_domain_randomization_noise_only_in_policy_input():
    e = env.make("position", domain_randomization=True, episode_steps=6)
    u = e.unwrapped
    obs, _ = e.reset(seed=3)
    # the clean pose (set by the reset) is the achieved goal; the policy sees a noisy one
    assert np.array_equal(obs["achieved_goal"], np.array(u.initial_cube_pose[0]))
    d = obs["observation"][27:30] - obs["achieved_goal"]
    assert 0 < np.abs(d).max() <= 0.002
    scale = u.initial_cube_pose[0][2] / 0.0325
    assert 0.95 <= scale <= 1.025 and scale != 1.0
    mass = pybullet.getDynamicsInfo(u._cube, -1, physicsClientId=u._cid)[0]
    assert 0.0705 <= mass <= 0.1175 and mass != 0.094
    # step_size 1: the camera frame at substep t = 100 k captures the pose before that substep, i.e.
    # the true pose read after the agent step that ended at t - 1: an exact, clean oracle
    e = env.make("position", domain_randomization=True, step_size=1, episode_steps=210)
    obs, _ = e.reset(seed=4)
    rng, frames = np.random.default_rng(0), 0
    for _ in range(210):
        before, goal = e.unwrapped.cube_state()[0], obs["desired_goal"]
        obs, _, _, _, info = e.step(rng.uniform(-0.3, 0.3, 9).astype(np.float32))
        if info["time_index"] % 100 == 0:
            frames += 1
            assert np.array_equal(obs["achieved_goal"], before)
            noise = obs["observation"][27:30] - obs["achieved_goal"]
            assert 0 < np.abs(noise).max() <= 0.002
        assert info["pos_error"] == pytest.approx(np.linalg.norm(obs["achieved_goal"] - goal))
        assert np.abs(obs["observation"][:9] - e.unwrapped.robot_state()[0]).max() <= 0.005 + 1e-12
    assert frames == 2


def test_env_check_env_both_tasks_and_reset_modes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for task in ("position", "pro"):
            check_env(env.make(task), skip_render_check=True)
        check_env(env.make("pro", reset_mode="exact"), skip_render_check=True)
        e = env.make("position")
        obs, _ = e.reset(seed=0)
        assert e.observation_space.contains(obs) and obs["desired_goal"].shape == (3,)
        assert env.make("pro").observation_space["desired_goal"].shape == (7,)


def test_env_bad_actions_and_settings_raise():
    e = env.make("position")
    e.reset(seed=0)
    for bad in (np.zeros(8), np.zeros((1, 9)), np.full(9, np.nan), np.r_[np.zeros(8), np.inf],
                np.full(9, 0.5)):
        with pytest.raises(ValueError):
            e.step(bad)
    with pytest.raises(ValueError, match="shape"):
        e.step(np.zeros(8))
    with pytest.raises(ValueError, match="unknown env setting"):
        env.make("position", episode_len=5)
    with pytest.raises(ValueError, match="task"):
        env.make("cube")
    with pytest.raises(ValueError, match="trajectory"):
        e.reset(seed=0, options={"trajectory": [(10, np.zeros(3))]})


def test_env_inplace_reset_restores_start_state_same_physics():
    a = env.make("pro", reset_mode="inplace", episode_steps=5)
    b = env.make("pro", reset_mode="exact", episode_steps=5)
    a.reset(seed=1)
    for act in _env_actions(1, 5):
        a.step(act)
    for seed in (9, 10, 11):
        obs, _ = a.reset(seed=seed)
        obs_b, _ = b.reset(seed=seed)
        assert np.array_equal(obs["observation"][:27], obs_b["observation"][:27])
        assert np.array_equal(obs["observation"][:9], env.Q_INIT.astype(np.float64))
        assert np.allclose(obs["achieved_goal"], obs_b["achieved_goal"], rtol=0, atol=1e-15)
        # same physics model, equal up to rounding-level effects of the kept contact caches (before
        # the fingers reach the cube: contact dynamics are chaotic and amplify them)
        for act in _env_actions(seed, 2):
            a.step(act)
            b.step(act)
            assert np.abs(a.cube_state()[0] - b.cube_state()[0]).max() < 1e-4
            assert np.abs(a.robot_state()[0] - b.robot_state()[0]).max() < 1e-4


def _env_aba(make_env, steps=25):
    """Episodes A (seed 3), B (seed 5), A again in one env and A in a fresh env from make_env(), the
    same random torques each time: every observation and achieved goal, stacked per episode."""
    acts = _env_actions(0, steps)

    def episode(e, seed):
        obs, _ = e.reset(seed=seed)
        rows = [np.r_[obs["observation"], obs["achieved_goal"], obs["desired_goal"]]]
        for a in acts:
            obs, *_ = e.step(a)
            rows.append(np.r_[obs["observation"], obs["achieved_goal"], obs["desired_goal"]])
        return np.array(rows)

    e = make_env()
    first, _, again = episode(e, 3), episode(e, 5), episode(e, 3)
    return first, again, episode(make_env(), 3)


@pytest.mark.parametrize("physics", ["official", "fast"])
@pytest.mark.parametrize("task", ["position", "pro"])
def test_env_reset_seed_gives_the_fresh_env_episode_whatever_ran_before(task, physics):
    """The default reset rebuilds the world: A, B, A in one env equals A in a fresh env, bit for bit,
    with and without domain randomization, in train and rrc mode. The reused env renders nothing
    (no visual shapes), the fresh one is env.make's default (with them): the same physics too."""
    for dr in (False, True):
        for mode in ("train", "rrc"):
            render_modes = iter([None, "rgb_array"])  # the reused env, then the fresh one

            def make_env(dr=dr, mode=mode, render_modes=render_modes):
                e = env.make(task, physics=physics, domain_randomization=dr, mode=mode)
                e.render_mode = next(render_modes)
                return e
            first, again, fresh = _env_aba(make_env)
            assert np.array_equal(first, again) and np.array_equal(first, fresh), (dr, mode)
            assert np.abs(first[-1, 27:30] - first[0, 27:30]).max() > 0.005  # the fingers moved the cube


@pytest.mark.parametrize("physics", ["official", "fast"])
def test_env_negative_control_inplace_reset_carries_the_previous_episode(physics):
    """reset_mode 'inplace' (body states reset, the contact caches kept): the second seed-3 episode
    differs from the first, while its first episode still equals a fresh env's."""
    first, again, fresh = _env_aba(lambda: env.make("position", physics=physics, reset_mode="inplace"))
    assert np.array_equal(first, fresh)
    assert not np.array_equal(first, again)


def test_env_gymnasium_make_after_check_env_equals_a_fresh_env_make():
    """check_env resets and steps the env; the next seeded episode is still a fresh env.make's."""
    acts = _env_actions(7, 30)
    for task, gym_id in env.GYM_IDS.items():
        wrapped, raw = gym.make(gym_id, physics="fast"), env.make(task, physics="fast")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(wrapped.unwrapped, skip_render_check=True)
        obs_w, obs = wrapped.reset(seed=11)[0], raw.reset(seed=11)[0]
        for a in acts:
            assert all(np.array_equal(obs[k], obs_w[k]) for k in obs)
            (obs, *rest), (obs_w, *rest_w) = raw.step(a), wrapped.step(a)
            assert rest[:3] == rest_w[:3]


def test_env_render_without_visual_shapes_says_how_to_get_them():
    e = env.make("position", physics="fast")
    e.render_mode = None
    e.reset(seed=0)
    with pytest.raises(RuntimeError, match="render_mode='rgb_array'"):
        e.render()


def test_env_start_yaw_walk_is_the_authors_random_walk_and_the_default_is_fresh():
    """The start yaw, written out from the env's own generator: goals (3 sample_goal calls), then
    xy ~ clip(N(0, 0.1), +-0.1), then one N(0, 1) draw n. Default: yaw = 2 atan(n), afresh each
    episode. start_yaw_walk: the authors' quaternion (0, 0, z_k, 1) normalised, z_k = z_(k-1) + n."""
    for walk in (False, True):
        e = env.make("position", physics="fast", start_yaw_walk=walk)
        e.reset(seed=4)  # the first step of the walk (z_1), or a first fresh draw
        z, yaws = e.unwrapped.start_yaw_z, []
        assert (z != 0.0) == walk
        for _ in range(60):
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = e.unwrapped.np_random.bit_generator.state
            for _ in range(3):
                env.sample_goal("position", rng)
            xy = np.clip(rng.normal(0, 0.1, 2), -0.1, 0.1)
            n = rng.normal()
            z = z + n if walk else n
            e.reset()
            pos, quat = e.unwrapped.initial_cube_pose
            q = np.array([0.0, 0.0, z, 1.0]) / math.hypot(z, 1.0)
            assert np.allclose(pos[:2], xy, rtol=0, atol=1e-12) and np.allclose(quat, q, rtol=0, atol=1e-12)
            sim_quat = e.unwrapped.cube_state()[1]  # where the simulator put it (after one substep)
            assert min(np.abs(sim_quat - q).max(), np.abs(sim_quat + q).max()) < 1e-3
            yaws.append(2 * math.atan(z))
        assert e.unwrapped.start_yaw_z == (z if walk else 0.0)
        off = np.degrees(np.pi - np.abs(np.array(yaws[-20:])))  # degrees from +-180 (axis-aligned)
        if walk:  # |z_k| ~ sqrt(k): late starts lie within a few tens of degrees of +-180
            assert np.median(off) < 45
        else:  # fresh: |yaw| = 2 atan(|N(0, 1)|), median 2 atan(0.674) = 68 deg, so off ~ 112 deg
            assert np.median(off) > 60


def test_env_lifted_flag_from_a_dropped_cube():
    """info['lifted']: the held camera pose's z above env.LIFT_HEIGHT. A cube released at 8 cm is
    seen there at t = 0 (held until the frame at t = 100); by t = 100 it has fallen
    0.5 g t^2 = 4.9 cm, past the floor, so it rests at 3.25 cm from then on."""
    e = env.make("position", physics="fast", episode_steps=6)
    e.reset(seed=0, options={"cube_pose": ((0.0, 0.0, 0.08), (0.0, 0.0, 0.0, 1.0))})
    lifted = [e.step(np.zeros(9, np.float32))[4]["lifted"] for _ in range(6)]
    assert lifted == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert env.CUBE_WIDTH / 2 < env.LIFT_HEIGHT < 0.056  # above the resting cube, below Pro's lowest goal


def _corner_up_quat():
    """xyzw of the rotation that turns the cube's body diagonal (1, 1, 1) / sqrt(3) onto world z."""
    d = np.ones(3) / np.sqrt(3)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.arccos(d[2])).as_quat()


def test_env_lowest_corner_height_is_the_lowest_of_the_eight_corners():
    """env.lowest_corner_height against the 8 corners rotated by scipy, for 200 random poses (also
    unnormalised quaternions), and by hand: on a face z - w/2, on an edge z - w/sqrt(2), on a corner
    z - w sqrt(3)/2."""
    rng = np.random.default_rng(0)
    w = env.CUBE_WIDTH
    quats = Rotation.random(200, random_state=1).as_quat()
    pos = rng.uniform([-0.1, -0.1, 0.03], [0.1, 0.1, 0.12], (200, 3))
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * w / 2
    want = np.array([p[2] + Rotation.from_quat(q).apply(corners)[:, 2].min() for p, q in zip(pos, quats)])
    np.testing.assert_allclose(env.lowest_corner_height(pos, quats), want, atol=1e-12)
    np.testing.assert_allclose(env.lowest_corner_height(pos, 3.0 * quats), want, atol=1e-12)
    edge = Rotation.from_euler("x", 45, degrees=True).as_quat()
    for q, drop in (((0, 0, 0, 1), w / 2), (edge, w / np.sqrt(2)), (_corner_up_quat(), w * np.sqrt(3) / 2)):
        assert env.lowest_corner_height((0.0, 0.0, 0.1), q) == pytest.approx(0.1 - drop, abs=1e-12)


def test_env_airborne_flag_counts_a_cube_off_the_floor_not_one_tipped_onto_a_corner():
    """info['airborne']: the held pose's lowest corner above env.AIRBORNE_CLEARANCE. A cube stood on
    a corner (centre at w sqrt(3)/2 = 5.63 cm) is 'lifted' by the centre test but not airborne; a
    cube released flat at 8 cm is both at t = 0 and neither once it rests."""
    w = env.CUBE_WIDTH
    e = env.make("position", physics="fast", episode_steps=2)
    e.reset(seed=0, options={"cube_pose": ((0.0, 0.0, w * np.sqrt(3) / 2 + 1e-4), _corner_up_quat())})
    info = e.step(np.zeros(9, np.float32))[4]  # the t = 0 camera frame: the pose as placed
    assert (info["lifted"], info["airborne"]) == (1.0, 0.0)
    e = env.make("position", physics="fast", episode_steps=6)
    e.reset(seed=0, options={"cube_pose": ((0.0, 0.0, 0.08), (0.0, 0.0, 0.0, 1.0))})
    airborne = [e.step(np.zeros(9, np.float32))[4]["airborne"] for _ in range(6)]
    assert airborne == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert 0.0 < env.AIRBORNE_CLEARANCE < env.LIFT_HEIGHT - w / 2


def test_env_uniform_goal_duration_schedule():
    # the reference Pro test script's schedule: a new goal every 5000 simulator steps (24 goals)
    traj = env.sample_rrc_trajectory("pro", np.random.default_rng(0), goal_duration=5000)
    assert [t for t, _ in traj] == list(range(0, 120000, 5000))
    assert all(g.shape == (7,) for _, g in traj)
    with pytest.raises(ValueError, match="goal_duration"):
        env.sample_rrc_trajectory("pro", np.random.default_rng(0), goal_duration=0)


# ------------------------------------------------------------------------------------------------
# RRC start pose, robot model and the fast training physics (issue 12)
# ------------------------------------------------------------------------------------------------


def _env_zero_torque_prefix(traj, platform, steps=40):
    """Zero torque on our RRC env and on `platform` for `steps` agent steps (2000 of the 120,000
    simulator steps): (bit-identical at every agent step?, our score, evaluate_state sum)."""
    e = env.make("position", mode="rrc", reset_mode="exact")
    e.reset(seed=0, options={"trajectory": traj})
    zero = np.zeros(9, dtype=np.float32)  # float32, as a gym Box action (float64 diverges)
    t = platform.append_desired_action(platform.Action(torque=zero))
    ours_score = ref_score = 0.0
    same = True
    for _ in range(steps):
        _, _, _, _, info = e.step(zero)
        for _ in range(50):
            t = platform.append_desired_action(platform.Action(torque=zero))
            pos = platform.get_camera_observation(t).filtered_object_pose.position
            ref_score -= mct.evaluate_state(traj, t, pos)
        ours_score += info["rrc_score"]
        ro = platform.get_robot_observation(t)
        q, dq, tau = e.robot_state()
        same &= np.array_equal(np.r_[q, dq, tau], np.r_[ro.position, ro.velocity, ro.torque])
        same &= all(np.array_equal(a, b) for a, b in zip(e.cube_state(), platform.cube.get_state()))
    return same, ours_score, ref_score


def test_env_rrc_zero_torque_prefix_equals_official_scorer_platform():
    """The platform exactly as the official scorer replay_action_log.py builds it (cube at
    move_cube_on_trajectory.INITIAL_CUBE_POSITION): bit-identical, same score as evaluate_state.
    Negative control: TriFingerPlatform's own default start (float32 z, 1.2e-9 m lower) diverges."""
    traj = env.sample_rrc_trajectory("position", np.random.default_rng(3))
    start = move_cube.Pose(position=mct.INITIAL_CUBE_POSITION)
    same, ours, ref = _env_zero_torque_prefix(traj, TriFingerPlatform(camera_delay_steps=0,
                                                                       initial_object_pose=start))
    assert same and ours == pytest.approx(ref, rel=1e-12)
    same, _, _ = _env_zero_torque_prefix(traj, TriFingerPlatform(camera_delay_steps=0))
    assert not same


def _env_dynamics(e):
    """getDynamicsInfo (mass, friction, inertia, inertial frame, restitution, ...) and joint info of
    every finger link, after the env's changeDynamics calls."""
    cid, fid = e.unwrapped._cid, e.unwrapped._fid
    n = pybullet.getNumJoints(fid, physicsClientId=cid)
    dyn = [pybullet.getDynamicsInfo(fid, link, physicsClientId=cid)[:10] for link in range(-1, n)]
    joints = [pybullet.getJointInfo(fid, j, physicsClientId=cid) for j in range(n)]
    return dyn, joints


def test_env_fast_masses_inertias_and_joints_equal_official():
    official, fast = env.make("position", physics="official"), env.make("position", physics="fast")
    official.reset(seed=0)
    fast.reset(seed=0)
    assert _env_dynamics(fast) == _env_dynamics(official)
    cube = [pybullet.getDynamicsInfo(e.unwrapped._cube, -1, physicsClientId=e.unwrapped._cid)[:10]
            for e in (official, fast)]
    assert cube[0] == cube[1]


def test_env_rrc2021_tip_masses():
    current, old = env.make("position"), env.make("position", robot="rrc2021")
    current.reset(seed=0)
    old.reset(seed=0)
    (dyn_c, joints_c), (dyn_o, joints_o) = _env_dynamics(current), _env_dynamics(old)
    assert joints_c == joints_o
    for link in range(len(dyn_c)):  # dyn[0] is the base (-1)
        if link - 1 in env.TIP_LINKS:
            assert dyn_c[link][0] == 0.0092 and dyn_o[link][0] == 0.031
            assert dyn_o[link][2] == pytest.approx((0.031 / 12 * 2e-4,) * 3, rel=1e-9)
            assert dyn_o[link][3] == (0.0, 0.0, 0.0)  # at the tip origin
        else:
            assert dyn_c[link] == dyn_o[link]


def test_env_fast_hulls_within_budget_and_inside_official_hulls():
    from scipy.spatial import ConvexHull

    report = env.hull_report()
    e = env.make("position", physics="fast")
    e.reset(seed=0)
    cid, fid = e.unwrapped._cid, e.unwrapped._fid
    for name, (_, budget, tol) in env.FAST_HULLS.items():
        official, fast = env.official_link_hulls()[name], env.fast_hulls()[name]["vertices"]
        eq = ConvexHull(official).equations
        assert len(fast) <= budget and report[name]["fast_vertices"] <= budget
        assert (fast @ eq[:, :3].T + eq[:, 3]).max() <= 1e-12  # inside the official hull
        assert env.hull_shrink(official, fast) <= tol  # and at most tol smaller anywhere
        for finger in range(3):  # the hull pybullet collides with
            link = env.FINGER_LINKS[name] + 7 * finger
            assert len(pybullet.getMeshData(fid, link, physicsClientId=cid)[1]) <= budget
    assert report["tip"]["max_shrink_mm"] <= 2.0 and report["lower"]["max_shrink_mm"] <= 2.0


@pytest.mark.parametrize("angle", [0.0, 2.0, 4.2])
def test_env_fast_cube_pushed_at_wall_stays_in_arena(angle):
    e = env.make("position", physics="fast", episode_steps=20)
    u = np.array([np.cos(angle), np.sin(angle), 0.0])
    e.reset(seed=0, options={"cube_pose": (0.12 * u + [0, 0, 0.0325], (0, 0, 0, 1))})
    cid, cube = e.unwrapped._cid, e.unwrapped._cube
    pybullet.resetBaseVelocity(cube, (1.5 * u).tolist(), [0, 0, 0], physicsClientId=cid)  # thrown at the wall
    radius = []
    for _ in range(20):
        e.step(np.zeros(9, dtype=np.float32))
        radius.append(np.hypot(*e.cube_state()[0][:2]))
    assert max(radius) > 0.15  # it reached the wall
    assert max(radius) < env.ARENA_RADIUS  # the centre never crossed it
    assert radius[-1] < env.ARENA_RADIUS - env.CUBE_WIDTH / 2 + 0.005  # and it rests inside


@pytest.mark.parametrize("key,value,choices", [("physics", "turbo", "'official', 'fast'"),
                                               ("robot", "rrc2020", "'current', 'rrc2021'")])
def test_env_bad_physics_and_robot_values_give_one_sentence(key, value, choices):
    with pytest.raises(ValueError) as err:
        env.make("position", **{key: value})
    msg = str(err.value)
    assert msg.startswith(f"{key}={value!r}") and choices in msg
    assert msg.endswith(".") and msg.count(". ") == 0 and "\n" not in msg


# ------------------------------------------------------------------------------------------------
# the tasks as registered Gymnasium ids (issue 41)
# ------------------------------------------------------------------------------------------------


def _env_wrapper_names(e):
    names = []
    while e is not e.unwrapped:
        names.append(type(e).__name__)
        e = e.env
    return names


def test_env_gymnasium_make_passes_check_env_for_both_ids():
    assert env.GYM_IDS == {"position": "TriFingerMoveCubeOnTrajectory-v0",
                           "pro": "TriFingerMoveCubeOnTrajectoryPro-v0"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env warns about the wrappers and the infinite obs bounds
        for task, gym_id in env.GYM_IDS.items():
            e = gym.make(gym_id, reward="sparse", physics="fast")
            check_env(e, skip_render_check=True)
            assert e.unwrapped.settings == env.EnvSettings(task=task, reward="sparse", physics="fast")
            # gymnasium.make adds the env checker and the order enforcer, no TimeLimit: the env truncates
            assert _env_wrapper_names(e) == ["OrderEnforcing", "PassiveEnvChecker"]
            assert e.spec.max_episode_steps is None
    e = gym.make(env.GYM_IDS["position"], episode_steps=7, physics="fast")
    e.reset(seed=0)
    truncated = [e.step(np.zeros(9, dtype=np.float32))[3] for _ in range(7)]
    assert truncated == [False] * 6 + [True]
    rrc = gym.make(env.GYM_IDS["pro"], mode="rrc", render_mode="rgb_array")
    assert rrc.unwrapped.max_steps == 2400 and rrc.render_mode == "rgb_array"


@pytest.mark.parametrize("physics", env.PHYSICS_CHOICES)
@pytest.mark.parametrize("task", env.TASKS)
def test_env_gymnasium_make_episode_equals_env_make(task, physics):
    """A whole 90-step training episode, same seed and actions: every observation key, reward,
    terminated / truncated flag and info value of gymnasium.make equals env.make's, and the env
    checker it adds warns about nothing."""
    raw = env.make(task, physics=physics)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        wrapped = gym.make(env.GYM_IDS[task], physics=physics)
        results = [(raw.reset(seed=5), wrapped.reset(seed=5))]
        results += [(raw.step(a), wrapped.step(a)) for a in _env_actions(5, 90)]
    assert [str(w.message) for w in caught] == []
    for ours, theirs in results:
        (obs, *rest, info), (obs_w, *rest_w, info_w) = ours, theirs
        assert obs.keys() == obs_w.keys() and all(np.array_equal(obs[k], obs_w[k]) for k in obs)
        assert rest == rest_w and all(type(a) is type(b) for a, b in zip(rest, rest_w))
        assert info.keys() == info_w.keys() and all(np.array_equal(info[k], info_w[k]) for k in info)
    assert [r[0][3] for r in results[1:]] == [False] * 89 + [True]  # truncated at step 90, by the env


def test_env_gymnasium_wrappers_keep_compute_reward():
    """compute_reward, relabel_mask, goal_window and reward_bounds through the wrappers of
    gymnasium.make (env.unwrapped and get_wrapper_attr, as SB3's HerReplayBuffer reads them) equal
    the raw env's, for every reward on batches and single goals."""
    rng = np.random.default_rng(0)
    for task, gym_id in env.GYM_IDS.items():
        for reward in env.REWARDS:
            raw, e = env.make(task, reward=reward), gym.make(gym_id, reward=reward)
            goals = np.stack([env.sample_goal(task, rng) for _ in range(24)]).reshape(2, 12, -1)
            achieved = goals + rng.normal(0, 0.02, goals.shape)
            for ag, g in ((achieved, goals), (achieved[0, 0], goals[0, 0])):
                want = raw.compute_reward(ag, g, None)
                for fn in (e.unwrapped.compute_reward, e.get_wrapper_attr("compute_reward")):
                    got = fn(ag, g, None)
                    assert np.array_equal(got, want) and type(got) is type(want)
            for name in ("relabel_mask", "goal_window", "reward_bounds"):
                assert np.array_equal(e.get_wrapper_attr(name), getattr(raw, name))


@pytest.mark.parametrize("bad", [{"episode_len": 5}, {"physics": "turbo"}, {"reward": "dense"},
                                 {"episode_steps": 0}])
def test_env_gymnasium_make_bad_settings_give_the_env_make_error(bad):
    with pytest.raises(ValueError) as ours:
        env.make("position", **bad)
    with pytest.raises(ValueError) as theirs:
        gym.make(env.GYM_IDS["position"], **bad)
    assert str(theirs.value) == str(ours.value)
    with pytest.raises(ValueError) as render:
        gym.make(env.GYM_IDS["pro"], render_mode="human")
    assert str(render.value) == "render_mode='human' is not supported; use one of None, 'rgb_array'."


def test_env_second_import_registers_once_without_warning():
    """env.py executed again (a second copy of the module, as importlib.reload does) keeps the first
    registration and warns nothing (gymnasium.register warns when it overrides an id)."""
    specs = {gym_id: gym.spec(gym_id) for gym_id in env.GYM_IDS.values()}
    loader = importlib.util.spec_from_file_location("env_second_import", env.__file__)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loader.loader.exec_module(importlib.util.module_from_spec(loader))
    assert [str(w.message) for w in caught] == []
    assert {gym_id: gym.spec(gym_id) for gym_id in env.GYM_IDS.values()} == specs
    assert gym.spec(env.GYM_IDS["pro"]).entry_point == "env:gym_make"


# ================================================================================================
# her.py: episode replay buffer and HER (issue 3)
# ================================================================================================


# ------------------------------------------------------------------------------------------------
# HER on hand-built episodes
# ------------------------------------------------------------------------------------------------
def _her_episodes(n_ep=7, T=90, window=30):
    """Episodes whose arrays encode where they come from.

    obs[e, t]  = [e, t]                      (decodes the sampled episode and step)
    ag[e, t]   = [1000 e + t, -(1000 e + t), 5 + 0.01 t]   (decodes the step an achieved goal is from)
    g[e, t]    = [-7 - w, 7 + w, 0.5 + 0.1 e], w = t // window (one goal per window, never equal to ag)
    """
    e = np.arange(n_ep)[:, None].astype(np.float64)
    t1 = np.arange(T + 1)[None, :].astype(np.float64)
    t = np.arange(T)[None, :]
    obs = np.stack(np.broadcast_arrays(e, t1), axis=-1)
    code = 1000 * e + t1
    ag = np.stack([code, -code, 5 + 0.01 * np.broadcast_to(t1, code.shape)], axis=-1)
    w = np.broadcast_to(t // window, (n_ep, T)).astype(np.float64)
    g = np.stack([-7 - w, 7 + w, np.broadcast_to(0.5 + 0.1 * e, (n_ep, T))], axis=-1)
    actions = np.zeros((n_ep, T, 2))
    return {"obs": obs, "ag": ag, "g": g, "actions": actions}


def _her_reward(ag, g, info):
    """-[||ag - g|| > 0.5] over the last axis (a sparse reward; the oracle is written separately)."""
    return -(np.linalg.norm(ag - g, axis=-1) > 0.5).astype(np.float32)


def _her_sample(episodes, n, future_p=0.8, mask=(True, True, False), window=30, seed=0):
    calls = []

    def reward_fn(ag, g, info):
        calls.append((ag.shape, g.shape, info))
        return _her_reward(ag, g, info)

    out = her.sample_her_transitions(episodes, n, future_p, None if mask is None else np.array(mask), window,
                                     reward_fn, np.random.default_rng(seed))
    return out, calls


def test_her_future_goal_from_own_window_only():
    T, window = 90, 30
    eps = _her_episodes(T=T, window=window)
    out, _ = _her_sample(eps, 20000, window=window)
    e = out["obs"][:, 0].astype(int)
    t = out["obs"][:, 1].astype(int)
    orig = eps["g"][e, t]
    relabelled = np.any(out["g"][:, :2] != orig[:, :2], axis=1)
    assert relabelled.any()
    # decode the step the hindsight goal came from; it must be an achieved goal of the SAME episode
    code = out["g"][relabelled, 0].astype(int)
    np.testing.assert_array_equal(out["g"][relabelled, 1], -code)
    src_e, src_t = code // 1000, code % 1000
    np.testing.assert_array_equal(src_e, e[relabelled])
    tr = t[relabelled]
    t_end = np.array([window * math.ceil((x + 1) / window) for x in tr])
    assert np.all(src_t >= tr + 1) and np.all(src_t <= t_end)
    # never another goal's window: the source step lies in the same window, or is its end (T_end)
    assert np.all((src_t - 1) // window == tr // window)
    # both ends are reachable (T_end is included; t + 1 too)
    assert np.any(src_t == t_end) and np.any(src_t == tr + 1)
    # roughly uniform over {t+1..T_end}: for t = 0 the mean source step is (1 + 30) / 2
    assert abs(src_t[tr == 0].mean() - 15.5) < 3.0


def test_her_z_never_changes_with_xy_mask():
    eps = _her_episodes()
    out, _ = _her_sample(eps, 20000, mask=(True, True, False))
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    np.testing.assert_array_equal(out["g"][:, 2], eps["g"][e, t, 2])
    assert np.any(out["g"][:, 0] != eps["g"][e, t, 0])


def test_her_relabel_fraction_is_future_p():
    eps = _her_episodes()
    for p in (0.8, her.future_p_from_replay_k(4)):
        out, _ = _her_sample(eps, 40000, future_p=p, seed=3)
        e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
        frac = np.mean(np.any(out["g"] != eps["g"][e, t], axis=1))
        assert abs(frac - 0.8) < 0.02, frac


def test_her_g_next_is_g_and_rewards_recomputed_in_one_call():
    eps = _her_episodes()
    out, calls = _her_sample(eps, 5000, seed=5)
    np.testing.assert_array_equal(out["g_next"], out["g"])
    assert len(calls) == 1 and calls[0][0] == (5000, 3) and calls[0][2] is None
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    np.testing.assert_array_equal(out["obs_next"], eps["obs"][e, t + 1])
    np.testing.assert_array_equal(out["ag_next"], eps["ag"][e, t + 1])
    np.testing.assert_array_equal(out["actions"], eps["actions"][e, t])
    # oracle: the reward of every sample, written out per sample, on the relabelled goal
    oracle = np.array([0.0 if np.sqrt(np.sum((eps["ag"][a, b + 1] - gg) ** 2)) <= 0.5 else -1.0
                       for a, b, gg in zip(e, t, out["g"])])
    np.testing.assert_array_equal(out["r"], oracle)
    assert out["r"].shape == (5000,)


def test_her_relabelled_next_step_goal_gives_zero_reward():
    """A goal relabelled with ag[t+1] is achieved by the transition: r = 0 under the full mask."""
    eps = _her_episodes()
    out, _ = _her_sample(eps, 20000, mask=None, seed=2)
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    hit = np.all(out["g"] == eps["ag"][e, t + 1], axis=1)
    assert hit.sum() > 100
    assert np.all(out["r"][hit] == 0.0)
    assert np.all(out["r"][~np.any(out["g"] != eps["g"][e, t], axis=1)] == -1.0)


def test_her_future_p_zero_relabels_nothing():
    eps = _her_episodes()
    out, _ = _her_sample(eps, 10000, future_p=0.0)
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    np.testing.assert_array_equal(out["g"], eps["g"][e, t])
    assert np.all(out["r"] == -1.0)


def test_her_generic_env_relabels_all_within_whole_episode():
    class _Plain(gym.Env):
        pass

    T = 50
    mask, window = her.env_her_params(_Plain(), T)
    assert mask is None and window == T
    eps = _her_episodes(T=T, window=1000)
    out, _ = _her_sample(eps, 20000, mask=mask, window=window)
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    rel = np.any(out["g"] != eps["g"][e, t], axis=1)
    src_t = out["g"][rel, 0].astype(int) % 1000
    np.testing.assert_array_equal(out["g"][rel], eps["ag"][e[rel], src_t])  # all 3 components replaced
    assert src_t.max() == T and np.any(src_t - t[rel] > 30)  # windows span the whole episode

    class _Cube(gym.Env):
        relabel_mask = np.array([True, True, False])
        goal_window = 30

    mask, window = her.env_her_params(_Cube(), 90)
    np.testing.assert_array_equal(mask, [True, True, False])
    assert window == 30


def test_her_window_not_dividing_T_is_capped_at_T():
    T = 40
    eps = _her_episodes(T=T, window=30)
    out, _ = _her_sample(eps, 20000, window=30)
    e, t = out["obs"][:, 0].astype(int), out["obs"][:, 1].astype(int)
    rel = np.any(out["g"][:, :2] != eps["g"][e, t, :2], axis=1)
    src_t = out["g"][rel, 0].astype(int) % 1000
    late = t[rel] >= 30
    assert np.all(src_t[late] <= T) and np.any(src_t[late] == T) and np.all(src_t[~late] <= 30)


def test_her_buffer_store_sample_and_random_overwrite():
    T, cap = 10, 8
    rng = np.random.default_rng(0)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=cap * T, rng=rng)
    assert buf.capacity == cap and buf.n_episodes == 0

    def episode(i, b=1):
        ids = np.arange(i, i + b, dtype=np.float64)
        return {"obs": np.broadcast_to(ids[:, None, None], (b, T + 1, 2)).copy(),
                "ag": np.broadcast_to(ids[:, None, None], (b, T + 1, 3)).copy(),
                "g": np.broadcast_to(-ids[:, None, None] - 1, (b, T, 3)).copy(),
                "actions": np.zeros((b, T, 2))}

    buf.store(episode(0, 3))
    assert buf.n_episodes == 3 and buf.n_transitions == 30
    s = buf.sample(2000, 0.8, None, T, _her_reward)
    assert set(np.unique(s["obs"][:, 0])) == {0.0, 1.0, 2.0}  # never an empty slot
    buf.store(episode(3, 5))
    assert buf.n_episodes == cap
    first_overwritten = []
    for i in range(8, 208):
        buf.store(episode(i))
        assert buf.n_episodes == cap and buf.n_transitions == cap * T
        ids = buf.data["obs"][:, 0, 0]
        assert i in ids  # the new episode is stored
        first_overwritten.append(int(np.flatnonzero(ids == i)[0]))
    counts = np.bincount(first_overwritten, minlength=cap)
    assert np.all(counts > 5)  # every slot gets overwritten: random, not a FIFO pointer stuck in order
    assert len(set(first_overwritten[:cap])) < cap  # 8 random draws out of 8 slots almost surely repeat one
    with pytest.raises(ValueError, match="shape"):
        buf.store({"obs": np.zeros((1, T, 2)), "ag": np.zeros((1, T + 1, 3)), "g": np.zeros((1, T, 3)),
                   "actions": np.zeros((1, T, 2))})
    with pytest.raises(ValueError, match="empty"):
        her.ReplayBuffer(T, 2, 3, 2, size=80).sample(4, 0.8, None, T, _her_reward)


def _her_random_episodes(rng, k, T):
    return {"obs": rng.random((k, T + 1, 2), np.float32), "ag": rng.random((k, T + 1, 3), np.float32),
            "g": rng.random((k, T, 3), np.float32), "actions": rng.random((k, T, 2), np.float32)}


def test_her_buffer_on_disk_equals_the_buffer_at_each_epoch(tmp_path):
    """save_buffer every epoch (incl. random overwrites once full and snapshots); load_buffer at
    any saved epoch gives exactly the buffer of that epoch; later (stale) files are ignored."""
    T, rng = 5, np.random.default_rng(0)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
    meta = her.buffer_meta(buf, task="position")
    seen = {}
    for epoch in range(20):
        buf.store(_her_random_episodes(rng, 3, T))
        her.save_buffer(buf, tmp_path, epoch, meta)
        seen[epoch] = ({k: v.copy() for k, v in buf.data.items()}, buf.n_episodes)
    names = sorted(f.name for f in tmp_path.glob("*.npz"))
    assert any(n.startswith(her.SNAPSHOT) for n in names) and len(names) < 20  # disk stays bounded
    for epoch in (17, 18, 19):  # 19 = last save; 17, 18 = a checkpoint older than the last save
        fresh = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
        n, msg = her.load_buffer(fresh, tmp_path, epoch, meta)
        assert n == seen[epoch][1] == 10 and msg == f"restored 10 episodes from {tmp_path}."
        for k in her.KEYS:
            np.testing.assert_array_equal(fresh.data[k], seen[epoch][0][k])
    partial = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)  # before the buffer filled up
    shutil.rmtree(tmp_path)
    for epoch in range(2):
        partial.store(_her_random_episodes(rng, 3, T))
        her.save_buffer(partial, tmp_path, epoch, meta)
    fresh = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
    assert her.load_buffer(fresh, tmp_path, 0, meta)[0] == 3  # chunk 1 is past the checkpoint


def test_her_buffer_of_another_shape_or_task_is_refused(tmp_path):
    T, rng = 5, np.random.default_rng(1)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
    buf.store(_her_random_episodes(rng, 2, T))
    her.save_buffer(buf, tmp_path, 0, her.buffer_meta(buf, task="position"))
    for other, why in ((her.ReplayBuffer(T, 2, 3, 2, size=10 * T), "task position != pro"),
                       (her.ReplayBuffer(T, 2, 3, 2, size=20 * T), "capacity 10 != 20")):
        n, msg = her.load_buffer(other, tmp_path, 0, her.buffer_meta(other, task="pro" if "task" in why
                                                                      else "position"))
        assert n == 0 and other.n_episodes == 0 and why in msg and msg.endswith("it refills.")
        assert msg.count(".") >= 1 and "\n" not in msg
    n, msg = her.load_buffer(buf, tmp_path / "none", 0, her.buffer_meta(buf, task="position"))
    assert n == 0 and msg.startswith("no stored replay buffer")


def test_her_killed_save_never_leaves_a_loadable_half_chunk(tmp_path, monkeypatch):
    """A save that dies while writing (here: np.savez raises after writing half its bytes) leaves
    the previous epoch's files as they were; loading gives the buffer of that epoch."""
    T, rng = 5, np.random.default_rng(2)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
    meta = her.buffer_meta(buf, task="position")
    buf.store(_her_random_episodes(rng, 3, T))
    her.save_buffer(buf, tmp_path, 0, meta)
    before = {k: v.copy() for k, v in buf.data.items()}
    buf.store(_her_random_episodes(rng, 3, T))
    real = np.savez

    def dying_savez(f, **arrays):
        b = io.BytesIO()
        real(b, **arrays)
        f.write(b.getvalue()[: len(b.getvalue()) // 2])
        raise KeyboardInterrupt  # the process is stopped mid-write

    monkeypatch.setattr(her.np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        her.save_buffer(buf, tmp_path, 1, meta)
    monkeypatch.setattr(her.np, "savez", real)
    assert not (tmp_path / f"{her.CHUNK}00001.npz").exists()
    fresh = her.ReplayBuffer(T, 2, 3, 2, size=10 * T, rng=rng)
    assert her.load_buffer(fresh, tmp_path, 1, meta)[0] == 3
    for k in her.KEYS:
        np.testing.assert_array_equal(fresh.data[k], before[k])


def _her_damage(path, how):
    """Damage one stored buffer file as a full disk, a bad copy or a foreign file would."""
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) * 3 // 4])
    elif how == "garbage":
        path.write_bytes(os.urandom(300))
    elif how == "wrong dims":
        with np.load(path) as z:
            arrays = dict(z)
        np.savez(path, **{**arrays, "obs": arrays["obs"][..., :1]})
    else:  # unreadable: a folder where the file should be (np.load raises IsADirectoryError)
        path.unlink()
        path.mkdir()
    return {"truncated": "not a readable archive", "garbage": "not a readable archive",
            "wrong dims": "'obs' has shape", "unreadable": "not a readable archive"}[how]


@pytest.mark.parametrize("how", ["truncated", "garbage", "wrong dims", "unreadable"])
def test_her_damaged_buffer_file_is_skipped_and_the_rest_restored(tmp_path, how):
    """Epochs 0-2 saved, epoch 1's chunk damaged: load keeps epochs 0 and 2 (moved to the front,
    no empty slots), names the file and why in one sentence, and rewrites the folder so that the
    next load is clean and gives the same buffer."""
    T, rng = 5, np.random.default_rng(3)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    meta = her.buffer_meta(buf, task="position")
    for epoch in range(3):
        buf.store(_her_random_episodes(rng, 4, T))
        her.save_buffer(buf, tmp_path, epoch, meta)
    damaged = tmp_path / f"{her.CHUNK}00001.npz"
    why = _her_damage(damaged, how)
    fresh = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    n, msg = her.load_buffer(fresh, tmp_path, 2, meta)
    assert n == fresh.n_episodes == 8
    assert msg.startswith(f"skipped damaged {damaged} ({why}") and "restored 8 episodes" in msg
    assert msg.endswith(".") and "\n" not in msg
    for k in her.KEYS:  # epoch 0's episodes (slots 0-3), then epoch 2's (slots 8-11)
        np.testing.assert_array_equal(fresh.data[k][:8], np.concatenate([buf.data[k][:4], buf.data[k][8:12]]))
    again = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    assert her.load_buffer(again, tmp_path, 2, meta) == (8, f"restored 8 episodes from {tmp_path}.")
    for k in her.KEYS:
        np.testing.assert_array_equal(again.data[k][:8], fresh.data[k][:8])


def test_her_nothing_readable_refills_and_says_so(tmp_path):
    T, rng = 5, np.random.default_rng(4)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    meta = her.buffer_meta(buf, task="position")
    buf.store(_her_random_episodes(rng, 4, T))
    her.save_buffer(buf, tmp_path, 0, meta)
    _her_damage(tmp_path / f"{her.CHUNK}00000.npz", "garbage")
    fresh = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    n, msg = her.load_buffer(fresh, tmp_path, 0, meta)
    assert n == fresh.n_episodes == 0 and msg.endswith("nothing else was readable, so it refills.")
    (tmp_path / "meta.json").write_text("{not json")
    assert her.load_buffer(fresh, tmp_path, 0, meta) == (
        0, f"the stored replay buffer in {tmp_path} has an unreadable meta.json; it refills.")


def test_her_failed_save_leaves_no_file_and_the_next_save_writes_the_episodes(tmp_path, monkeypatch):
    """np.savez raising OSError (no space left) mid-write: save_buffer raises it, leaves no chunk
    and no temporary file, and keeps the episodes unsaved; the next save writes both epochs'."""
    T, rng = 5, np.random.default_rng(5)
    buf = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    meta = her.buffer_meta(buf, task="position")
    buf.store(_her_random_episodes(rng, 3, T))
    real = np.savez

    def full_disk(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(her.np, "savez", full_disk)
    with pytest.raises(OSError, match="No space left"):
        her.save_buffer(buf, tmp_path, 0, meta)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["meta.json"]
    monkeypatch.setattr(her.np, "savez", real)
    buf.store(_her_random_episodes(rng, 3, T))
    her.save_buffer(buf, tmp_path, 1, meta)
    fresh = her.ReplayBuffer(T, 2, 3, 2, size=20 * T, rng=rng)
    assert her.load_buffer(fresh, tmp_path, 1, meta)[0] == 6
    for k in her.KEYS:
        np.testing.assert_array_equal(fresh.data[k], buf.data[k])


def test_her_sampling_never_copies_the_buffer():
    """Peak memory of one sample() is a few batch-sized arrays, far below one copy of the filled part."""
    T, n = 90, 3000
    buf = her.ReplayBuffer(T, 41, 3, 9, size=4000 * T, rng=np.random.default_rng(0))
    for _ in range(n // 500):
        buf.store({"obs": np.ones((500, T + 1, 41), np.float32), "ag": np.ones((500, T + 1, 3), np.float32),
                   "g": np.zeros((500, T, 3), np.float32), "actions": np.zeros((500, T, 9), np.float32)})
    filled_bytes = sum(v[:n].nbytes for v in buf.data.values())  # ~ 60 MB
    buf.sample(256, 0.8, np.array([True, True, False]), 30, _her_reward)
    tracemalloc.start()
    for _ in range(5):
        buf.sample(256, 0.8, np.array([True, True, False]), 30, _her_reward)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < filled_bytes / 50, (peak, filled_bytes)


# ================================================================================================
# ddpg.py: normalizers, DDPG, checkpoints, worker synchronisation (issue 3)
# ================================================================================================


# ------------------------------------------------------------------------------------------------
# Normalizer
# ------------------------------------------------------------------------------------------------
def test_ddpg_normalizer_matches_numpy_reference_math():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (10, 57, 33)]
    chunks[1][0, 0] = 1e4  # clipped to 200 before it enters the sums
    chunks[2][:, 3] = 0.7  # no spread at all in the last chunk for dim 3
    norm = ddpg.Normalizer(4, eps=0.01, clip_range=5.0, clip_obs=200.0)
    for c in chunks:
        norm.update(c)
        norm.recompute_stats()
    x = np.clip(np.concatenate(chunks), -200, 200)
    count = 1 + len(x)  # total_count starts at 1 (reference)
    mean = x.sum(0) / count
    std = np.sqrt(np.maximum(0.01 ** 2, (x ** 2).sum(0) / count - mean ** 2))
    np.testing.assert_allclose(norm.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(norm.std, std, rtol=1e-12)
    v = rng.normal(3.0, 30.0, size=(100, 4))
    np.testing.assert_allclose(norm.normalize(v), np.clip((v - mean) / std, -5, 5), rtol=1e-5, atol=1e-5)
    assert norm.normalize(v).dtype == np.float32
    # a constant input dimension hits the std floor eps
    n2 = ddpg.Normalizer(2)
    n2.update(np.full((50, 2), 4.0))
    n2.recompute_stats()
    np.testing.assert_allclose(n2.mean, 200.0 / 51)
    np.testing.assert_allclose(n2.std, np.sqrt(max(1e-4, 800.0 / 51 - (200.0 / 51) ** 2)))
    # state round trip (also through lists), and per-dimension counts
    sd = norm.state_dict()
    n3 = ddpg.Normalizer(4)
    n3.load_state_dict({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in sd.items()})
    np.testing.assert_array_equal(n3.mean, norm.mean)
    np.testing.assert_array_equal(n3.std, norm.std)
    sd["count"] = np.array([1.0, 2.0, 4.0, 8.0])
    sd["sum"] = np.array([2.0, 2.0, 2.0, 2.0])
    sd["sumsq"] = np.array([4.0, 4.0, 4.0, 4.0])
    n3.load_state_dict(sd)
    np.testing.assert_allclose(n3.mean, [2.0, 1.0, 0.5, 0.25])
    n3.update(np.ones((2, 4)))
    n3.recompute_stats()
    np.testing.assert_allclose(n3.mean, np.array([4.0, 4.0, 4.0, 4.0]) / np.array([3.0, 4.0, 6.0, 10.0]))
    with pytest.raises(ddpg.UsageError, match="dimensions"):
        ddpg.Normalizer(5).load_state_dict(norm.state_dict())


# ------------------------------------------------------------------------------------------------
# DDPG math
# ------------------------------------------------------------------------------------------------
def _ddpg_batch(rng, B=64, obs_dim=5, goal_dim=3, act_dim=2, max_action=0.5):
    return {"obs": rng.normal(size=(B, obs_dim)).astype(np.float32),
            "g": rng.normal(size=(B, goal_dim)).astype(np.float32),
            "actions": rng.uniform(-max_action, max_action, (B, act_dim)).astype(np.float32),
            "obs_next": rng.normal(size=(B, obs_dim)).astype(np.float32),
            "r": -rng.integers(0, 2, B).astype(np.float32)}


def _ddpg_agent(seed=0, max_action=0.5, **cfg):
    torch.manual_seed(seed)
    return ddpg.DDPG(5, 3, 2, max_action, ddpg.DDPGConfig(**cfg), reward_bounds=(-1.0, 0.0))


def test_ddpg_networks_are_the_paper_architecture():
    agent = ddpg.DDPG(41, 3, 9, 0.397, reward_bounds=(-1.0, 0.0))
    assert ddpg.DDPG(41, 3, 9, 0.397, reward_bounds=(-2.35, 0.0)).clip_return == pytest.approx((-117.5, 0.0))
    lin = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(44, 256), (256, 256), (256, 256), (256, 9)]
    assert agent.actor.net[0] is lin[0]
    assert sum(isinstance(m, torch.nn.ReLU) for m in agent.actor.net) == 3
    lin_c = [m for m in agent.critic.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin_c] == [(53, 256), (256, 256), (256, 256), (256, 1)]
    x = torch.randn(7, 44) * 100
    a = agent.actor(x)
    torch.testing.assert_close(a, 0.397 * torch.tanh(agent.actor.net(x)))
    act = torch.rand(7, 9) * 0.794 - 0.397
    torch.testing.assert_close(agent.critic(x, act), agent.critic.net(torch.cat([x, act / 0.397], 1)))
    assert agent.clip_return == pytest.approx((-50.0, 0.0))
    c = ddpg.DDPGConfig()
    assert (c.gamma, c.lr_actor, c.lr_critic, c.polyak, c.action_l2, c.batch_size, c.noise_eps, c.random_eps,
            c.clip_obs, c.clip_range) == (0.98, 1e-3, 1e-3, 0.95, 1.0, 256, 0.2, 0.3, 200.0, 5.0)
    assert agent.actor_optim.defaults["lr"] == 1e-3 and agent.critic_optim.defaults["lr"] == 1e-3


def test_ddpg_update_losses_target_clamp_and_step_order():
    rng = np.random.default_rng(0)
    agent = _ddpg_agent()
    b = _ddpg_batch(rng)
    b["g_next"] = b["g"]
    agent.o_norm.update(b["obs"])
    agent.g_norm.update(b["g"])
    agent.o_norm.recompute_stats()
    agent.g_norm.recompute_stats()
    with torch.no_grad():  # make Q' large and positive so the upper clamp (0) binds for many samples
        agent.critic_target.net[-1].bias.fill_(30.0)
    before = copy.deepcopy(agent)
    info = agent.update(b)

    # oracle, written out from the paper / the reference ddpg_agent_rrc.py with the pre-update networks
    def norm(n, v):
        return torch.tensor(np.clip((np.clip(v, -200, 200) - n.mean) / n.std, -5, 5), dtype=torch.float32)

    x = torch.cat([norm(before.o_norm, b["obs"]), norm(before.g_norm, b["g"])], 1)
    xn = torch.cat([norm(before.o_norm, b["obs_next"]), norm(before.g_norm, b["g"])], 1)
    a = torch.tensor(b["actions"])
    r = torch.tensor(b["r"])[:, None]
    with torch.no_grad():
        qn = before.critic_target.net(torch.cat([xn, before.actor_target(xn) / 0.5], 1))
        y_raw = r + 0.98 * qn
        y = torch.minimum(torch.maximum(y_raw, torch.tensor(-50.0)), torch.tensor(0.0))
        assert (y_raw > 0).any()  # the clamp matters here
        q = before.critic.net(torch.cat([x, a / 0.5], 1))
        critic_loss = ((q - y) ** 2).mean()
        pi = 0.5 * torch.tanh(before.actor.net(x))
        actor_loss = -before.critic.net(torch.cat([x, pi / 0.5], 1)).mean() + 1.0 * ((pi / 0.5) ** 2).mean()
    assert info["critic_loss"] == pytest.approx(critic_loss.item(), rel=1e-5)
    assert info["actor_loss"] == pytest.approx(actor_loss.item(), rel=1e-5)
    assert info["q_mean"] == pytest.approx(q.mean().item(), rel=1e-5)
    # the actor step used the critic from BEFORE the critic step: replay with torch.optim by hand
    ref = copy.deepcopy(before)
    pi = ref.actor(x)
    loss_a = -ref.critic(x, pi).mean() + ((pi / 0.5) ** 2).mean()
    ref.actor_optim.zero_grad()
    loss_a.backward()
    ref.actor_optim.step()
    for p, q_ in zip(agent.actor.parameters(), ref.actor.parameters()):
        torch.testing.assert_close(p, q_)
    ref.critic_optim.zero_grad()
    ((ref.critic(x, a) - y) ** 2).mean().backward()
    ref.critic_optim.step()
    for p, q_ in zip(agent.critic.parameters(), ref.critic.parameters()):
        torch.testing.assert_close(p, q_)
    # targets are untouched by update(); soft_update is polyak averaging
    for p, q_ in zip(agent.critic_target.parameters(), before.critic_target.parameters()):
        torch.testing.assert_close(p, q_)
    agent.soft_update()
    for tgt, net, old in ((agent.actor_target, agent.actor, before.actor_target),
                          (agent.critic_target, agent.critic, before.critic_target)):
        for pt, pn, po in zip(tgt.parameters(), net.parameters(), old.parameters()):
            torch.testing.assert_close(pt, 0.95 * po + 0.05 * pn)


def test_ddpg_act_exploration_rules():
    rng = np.random.default_rng(0)
    agent = _ddpg_agent(max_action=0.5)
    obs, g = rng.normal(size=(20000, 5)), rng.normal(size=(20000, 3))
    det = agent.act(obs, g)
    assert det.shape == (20000, 2) and det.dtype == np.float32 and np.all(np.abs(det) <= 0.5)
    single = agent.act(obs[0], g[0])
    assert single.shape == (2,)
    np.testing.assert_allclose(single, det[0], rtol=1e-6)
    rand = agent.act(obs, g, explore=True, noise_eps=0.0, random_eps=0.3, rng=rng)
    changed = np.any(rand != det, axis=1)
    assert abs(changed.mean() - 0.3) < 0.02
    assert abs(rand[changed].std() - 1.0 / np.sqrt(12)) < 0.01  # U(-0.5, 0.5) std
    noisy = agent.act(obs, g, explore=True, noise_eps=0.2, random_eps=0.0, rng=rng)
    d = (noisy - det)[np.abs(det) < 0.05]  # far from the bounds: plain N(0, (0.2 * 0.5)^2)
    assert abs(d.std() - 0.1) < 0.005 and abs(d.mean()) < 0.005
    wild = agent.act(obs, g, explore=True, noise_eps=2.0, random_eps=0.0, rng=rng)
    assert np.all(np.abs(wild) <= 0.5) and np.mean(np.abs(wild) == 0.5) > 0.5  # clipped to +-max_action
    with pytest.raises(ValueError, match="expects"):
        agent.act(np.zeros(4), np.zeros(3))


# ------------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------------
def test_ddpg_checkpoint_round_trip_and_policy(tmp_path):
    rng = np.random.default_rng(1)
    agent = _ddpg_agent(seed=1)
    for _ in range(3):
        b = _ddpg_batch(rng)
        b["g_next"] = b["g"]
        agent.update_normalizer(b)
        agent.update(b)
    agent.soft_update()
    gen = np.random.default_rng(7)
    ckpt = ddpg.build_checkpoint(agent, task="position", env_id=None, epoch=3, env_steps=1234,
                                 config={"seed": 1},
                                 rng={"numpy": gen.bit_generator.state, "torch": torch.get_rng_state()},
                                 metrics={"success_rate": 0.5})
    path = tmp_path / "sub" / "checkpoint.pt"
    ddpg.save_checkpoint(path, ckpt)
    assert sorted(os.listdir(path.parent)) == ["checkpoint.pt"]  # no temp file left behind
    loaded = ddpg.load_checkpoint(path)
    assert loaded["format"] == "ddpg-her-v1" and loaded["epoch"] == 3 and loaded["env_steps"] == 1234
    assert loaded["dims"] == {"obs": 5, "goal": 3, "action": 2} and loaded["max_action"] == 0.5
    g2 = np.random.default_rng()
    g2.bit_generator.state = loaded["rng"]["numpy"]
    assert g2.integers(1 << 62) == gen.integers(1 << 62)
    other = _ddpg_agent(seed=99)
    other.load_state_dict(loaded)
    np.testing.assert_array_equal(ddpg.parameters_fingerprint(other), ddpg.parameters_fingerprint(agent))
    np.testing.assert_array_equal(other.o_norm.mean, agent.o_norm.mean)
    np.testing.assert_array_equal(other.g_norm.std, agent.g_norm.std)
    # same optimizer state: one more identical update gives identical parameters
    b = _ddpg_batch(rng)
    b["g_next"] = b["g"]
    agent.update(b)
    other.update(b)
    np.testing.assert_array_equal(ddpg.parameters_fingerprint(other), ddpg.parameters_fingerprint(agent))
    # Policy and slim checkpoints
    pol = ddpg.Policy.from_checkpoint(path)
    obs, g = rng.normal(size=5), rng.normal(size=3)
    ref = ddpg.load_checkpoint(path)
    fresh = _ddpg_agent(seed=5)
    fresh.load_state_dict(ref)
    np.testing.assert_array_equal(pol({"observation": obs, "desired_goal": g, "achieved_goal": g}),
                                  fresh.act(obs, g))
    slim = ddpg.slim_checkpoint(ref)
    assert not {"actor_optim", "critic_optim", "actor_target", "critic_target", "rng"} & set(slim)
    ddpg.save_checkpoint(tmp_path / "slim.pt", slim)
    pol2 = ddpg.Policy.from_checkpoint(ddpg.load_checkpoint(tmp_path / "slim.pt"))
    np.testing.assert_array_equal(pol2.act(obs, g), pol.act(obs, g))
    fresh2 = _ddpg_agent(seed=6)
    fresh2.load_state_dict(slim)  # targets default to the online nets
    for p, q in zip(fresh2.actor_target.parameters(), fresh2.actor.parameters()):
        torch.testing.assert_close(p, q)
    with pytest.raises(ddpg.UsageError, match="dims"):
        ddpg.DDPG(6, 3, 2, 0.5).load_state_dict(ref)


class _CkptEvil:
    def __reduce__(self):
        return (os.system, ("echo pwned > " + os.path.join(tempfile.gettempdir(), "learner_pwned"),))


def test_ddpg_corrupted_checkpoints_raise_usage_error(tmp_path):
    agent = _ddpg_agent()
    good = tmp_path / "good.pt"
    ddpg.save_checkpoint(good, ddpg.build_checkpoint(agent))
    raw = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).bytes(5000))
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save({"hello": torch.zeros(2)}, tmp_path / "foreign.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with open(tmp_path / "evil.pt", "wb") as f:
        pickle.dump(_CkptEvil(), f)
    marker = os.path.join(tempfile.gettempdir(), "learner_pwned")
    if os.path.exists(marker):
        os.remove(marker)
    for name in ("trunc.pt", "noise.pt", "empty.pt", "foreign.pt", "list.pt", "evil.pt", "missing.pt"):
        with pytest.raises(ddpg.UsageError) as err:
            ddpg.load_checkpoint(tmp_path / name)
        msg = str(err.value)
        assert name in msg and msg.endswith(".") and msg.count("\n") == 0, msg
    assert not os.path.exists(marker)  # weights_only: the pickle's payload never ran
    with pytest.raises(ddpg.UsageError):
        ddpg.Policy.from_checkpoint(tmp_path / "trunc.pt")


# ------------------------------------------------------------------------------------------------
# Proof it learns: 2-D point mass, sparse reward, goals far from the start
# ------------------------------------------------------------------------------------------------
class _LearnPointEnv(gym.Env):
    """2-D point mass: pos += 0.1 a, a in [-1, 1]^2; goal on a circle of radius 0.7 around the start
    (within +-0.1 of the origin); sparse reward -[||pos - goal|| > 0.05]; 20 steps."""

    T = 20

    def __init__(self):
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(observation=gym.spaces.Box(-2.0, 2.0, (4,), np.float32),
                                                 achieved_goal=box, desired_goal=box)
        self.action_space = box

    def compute_reward(self, achieved_goal, desired_goal, info):
        d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(d > 0.05).astype(np.float32)

    def _obs(self):
        return {"observation": np.concatenate([self.pos, self.goal - self.pos]).astype(np.float32),
                "achieved_goal": self.pos.astype(np.float32), "desired_goal": self.goal.astype(np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.1, 0.1, 2)
        ang = self.np_random.uniform(0.0, 2 * np.pi)
        self.goal = 0.7 * np.array([np.cos(ang), np.sin(ang)])
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.clip(action, -1.0, 1.0), -1.0, 1.0)
        self.t += 1
        o = self._obs()
        r = float(self.compute_reward(o["achieved_goal"], o["desired_goal"], None))
        return o, r, False, self.t >= self.T, {"is_success": float(r == 0.0)}


def _learn_rollout(env, agent, rng, explore):
    T = env.T
    o, _ = env.reset(seed=int(rng.integers(1 << 31)))
    ep = {"obs": np.zeros((1, T + 1, 4), np.float32), "ag": np.zeros((1, T + 1, 2), np.float32),
          "g": np.zeros((1, T, 2), np.float32), "actions": np.zeros((1, T, 2), np.float32)}
    for t in range(T):
        ep["obs"][0, t], ep["ag"][0, t], ep["g"][0, t] = (o["observation"], o["achieved_goal"],
                                                          o["desired_goal"])
        a = agent.act(o["observation"], o["desired_goal"], explore=explore, rng=rng)
        ep["actions"][0, t] = a
        o, _, _, _, info = env.step(a)
    ep["obs"][0, T], ep["ag"][0, T] = o["observation"], o["achieved_goal"]
    return ep, info["is_success"]


def _learn_train(future_p, seed=0, epochs=24, cycles=10, batches=40):
    """A flat DDPG + HER loop on the public API (like train.py, single worker)."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    env = _LearnPointEnv()
    T = env.T
    # hidden=64 instead of the paper's 256 keeps the test fast; everything else is the paper's config
    agent = ddpg.DDPG(4, 2, 2, 1.0, ddpg.DDPGConfig(hidden=64), reward_bounds=(-1.0, 0.0))
    buf = her.ReplayBuffer(T, 4, 2, 2, size=200_000, rng=rng)
    mask, window = her.env_her_params(env, T)
    for _ in range(epochs):
        for _ in range(cycles):
            eps = [_learn_rollout(env, agent, rng, True)[0] for _ in range(2)]
            eps = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
            buf.store(eps)
            agent.update_normalizer(her.sample_her_transitions(eps, T, future_p, mask, window,
                                                               env.compute_reward, rng))
            for _ in range(batches):
                agent.update(buf.sample(agent.cfg.batch_size, future_p, mask, window, env.compute_reward))
            agent.soft_update()
    return float(np.mean([_learn_rollout(env, agent, rng, False)[1] for _ in range(100)]))


@pytest.mark.slow
def test_ddpg_learns_point_mass_with_her():
    assert _learn_train(future_p=0.8) >= 0.9


@pytest.mark.slow
def test_ddpg_same_budget_without_her_stays_far_below():
    assert _learn_train(future_p=0.0) <= 0.3


# ------------------------------------------------------------------------------------------------
# Two workers over torch.distributed (gloo)
# ------------------------------------------------------------------------------------------------
def _dist_worker(rank, world, init_file, out_dir):
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        res = {}
        for sync in ("params", "grads"):
            agent = _ddpg_agent(seed=100 + rank, sync=sync)  # different init on each worker ...
            res[f"{sync}_init_differs"] = ddpg.parameters_fingerprint(agent).copy()
            agent.o_norm.update(np.full((3, 5), float(rank + 1)))
            agent.o_norm.recompute_stats(average=False)  # local statistics only: they differ too
            ddpg.broadcast_from_rank0(agent)  # ... until rank 0's parameters are broadcast
            res[f"{sync}_o_mean"] = agent.o_norm.mean.copy()
            res[f"{sync}_start"] = copy.deepcopy(agent.state_dict())
            rng = np.random.default_rng(rank)  # different data on each worker
            batches = []
            for i in range(6):
                b = _ddpg_batch(rng)
                b["g_next"] = b["g"]
                batches.append(b)
                agent.update(b)
                if i == 0:
                    res[f"{sync}_after_first"] = ddpg.parameters_fingerprint(agent)
                if i % 3 == 2:
                    agent.soft_update()
            res[f"{sync}_batches"] = batches
            res[f"{sync}_final"] = ddpg.parameters_fingerprint(agent)
        # normalizer statistics are averaged across workers
        norm = ddpg.Normalizer(3)
        data = np.random.default_rng(10 + rank).normal(rank * 5.0, 1.0 + rank, size=(40 + 20 * rank, 3))
        norm.update(data)
        norm.recompute_stats()
        res["norm_data"] = data
        res["norm_mean"], res["norm_std"] = norm.mean, norm.std
        with open(os.path.join(out_dir, f"rank{rank}.pkl"), "wb") as f:
            pickle.dump(res, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddpg_two_workers_stay_identical_with_params_and_grads_sync(tmp_path):
    init_file = tmp_path / "dist_init"
    mp.start_processes(_dist_worker, args=(2, str(init_file), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    with open(tmp_path / "rank0.pkl", "rb") as f0, open(tmp_path / "rank1.pkl", "rb") as f1:
        r0, r1 = pickle.load(f0), pickle.load(f1)
    for sync in ("params", "grads"):
        assert not np.array_equal(r0[f"{sync}_init_differs"], r1[f"{sync}_init_differs"])
        np.testing.assert_array_equal(r0[f"{sync}_after_first"], r1[f"{sync}_after_first"])
        np.testing.assert_array_equal(r0[f"{sync}_final"], r1[f"{sync}_final"])  # bit-identical
        np.testing.assert_array_equal(r1[f"{sync}_o_mean"], np.full(5, 3.0 / 4))  # rank 0's: sum 3 / count 4
        # control: the same updates in one process on each worker's data alone give different parameters
        solo = []
        for res in (r0, r1):
            agent = _ddpg_agent(seed=0, sync=sync)
            agent.load_state_dict(res[f"{sync}_start"])
            agent.update(res[f"{sync}_batches"][0])
            solo.append(ddpg.parameters_fingerprint(agent))
        assert not np.allclose(solo[0], solo[1])
        if sync == "params":  # oracle: the synced parameters are the mean of the two solo updates
            np.testing.assert_allclose(r0["params_after_first"], (solo[0] + solo[1]) / 2, rtol=1e-5,
                                       atol=1e-6)
        else:  # oracle: mean of the two gradients = the gradient of one update on both batches together
            agent = _ddpg_agent(seed=0, sync=sync)
            agent.load_state_dict(r0["grads_start"])
            b0, b1 = r0["grads_batches"][0], r1["grads_batches"][0]
            agent.update({k: np.concatenate([b0[k], b1[k]]) for k in b0})
            np.testing.assert_allclose(r0["grads_after_first"], ddpg.parameters_fingerprint(agent),
                                       rtol=1e-4, atol=1e-6)
    # normalizer: both workers hold the reference's averaged statistics (sums / world, count starts at 1)
    d0, d1 = r0["norm_data"], r1["norm_data"]
    count = 1 + (len(d0) + len(d1)) / 2
    mean = (d0.sum(0) + d1.sum(0)) / 2 / count
    std = np.sqrt(np.maximum(1e-4, ((d0 ** 2).sum(0) + (d1 ** 2).sum(0)) / 2 / count - mean ** 2))
    for r in (r0, r1):
        np.testing.assert_allclose(r["norm_mean"], mean, rtol=1e-10)
        np.testing.assert_allclose(r["norm_std"], std, rtol=1e-10)
    np.testing.assert_array_equal(r0["norm_mean"], r1["norm_mean"])


# ================================================================================================
# kt.py: knowledge transfer (issue 4)
# ================================================================================================
_KT_ROOT = Path(__file__).resolve().parent


def _kt_teacher_ckpt(seed=0, task="position", obs=41, goal=3, act=9):
    """A random (untrained) teacher checkpoint with non-trivial normalizer statistics."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    agent = ddpg.DDPG(obs, goal, act, 0.397, ddpg.DDPGConfig(), reward_bounds=(-2.35, 0.0))
    agent.o_norm.update(rng.normal(0.3, 2.0, (700, obs)) * rng.uniform(0.01, 3.0, obs))
    agent.o_norm.recompute_stats()
    agent.g_norm.update(rng.normal(0.05, 0.08, (700, goal)))
    agent.g_norm.recompute_stats()
    return ddpg.build_checkpoint(agent, task=task, epoch=7)


def _kt_save(ckpt, tmp_path, name="teacher.pt"):
    path = tmp_path / name
    ddpg.save_checkpoint(path, ckpt)
    return str(path)


def _kt_student(seed=1):
    torch.manual_seed(seed)
    return ddpg.DDPG(41, 7, 9, 0.397, ddpg.DDPGConfig(), reward_bounds=(-3.35, 0.0))


def _kt_states(n=300, seed=2):
    """Random Pro states plus a few real Pro-env states (obs [N, 41], g [N, 7])."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 3.0, (n, 41))
    q = rng.standard_normal((n, 4))
    g = np.concatenate([rng.normal(0.0, 0.1, (n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)], 1)
    e = env.make("pro")
    o, _ = e.reset(seed=seed)
    env_obs, env_g = [], []
    for _ in range(8):
        env_obs.append(o["observation"])
        env_g.append(o["desired_goal"])
        o, *_ = e.step(e.action_space.sample())
    e.close()
    return np.concatenate([obs, env_obs]), np.concatenate([g, env_g])


def _kt_norm_np(state, x):
    """Independent normalizer: mean = sum / count, std = sqrt(max(eps^2, sumsq / count - mean^2))."""
    s, ss, c = (np.asarray(state[k], dtype=np.float64) for k in ("sum", "sumsq", "count"))
    mean = s / c
    std = np.sqrt(np.maximum(0.01 ** 2, ss / c - mean ** 2))
    return np.clip((np.clip(x, -200, 200) - mean) / std, -5, 5)


def _kt_mlp_np(state, x):
    """Forward of a 3 x 256 ReLU MLP from its state dict, in float64."""
    for i in (0, 2, 4, 6):
        w = np.asarray(state[f"net.{i}.weight"], dtype=np.float64)
        b = np.asarray(state[f"net.{i}.bias"], dtype=np.float64)
        x = x @ w.T + b
        if i < 6:
            x = np.maximum(x, 0.0)
    return x


def _kt_teacher_actor_np(ckpt, obs, g3):
    x = np.concatenate([_kt_norm_np(ckpt["o_norm"], obs), _kt_norm_np(ckpt["g_norm"], g3)], 1)
    return 0.397 * np.tanh(_kt_mlp_np(ckpt["actor"], x))


def _kt_teacher_critic_np(ckpt, obs, g3, a):
    x = np.concatenate([_kt_norm_np(ckpt["o_norm"], obs), _kt_norm_np(ckpt["g_norm"], g3), a / 0.397], 1)
    return _kt_mlp_np(ckpt["critic"], x)


def _kt_student_q(agent, obs, g, a):
    with torch.no_grad():
        return agent.critic(agent._inputs(obs.astype(np.float32), g.astype(np.float32)),
                            torch.as_tensor(a, dtype=torch.float32)).numpy()


def test_kt_widen_first_layer_zero_columns_keep_output():
    torch.manual_seed(0)
    lin = torch.nn.Linear(6, 4)
    wide = kt.widen_first_layer(lin.state_dict(), 3, 2)
    w = wide["weight"]
    assert w.shape == (4, 8)
    assert torch.equal(w[:, 3:5], torch.zeros(4, 2))
    assert torch.equal(w[:, :3], lin.weight.data[:, :3]) and torch.equal(w[:, 5:], lin.weight.data[:, 3:])
    x = torch.randn(10, 6)
    x_wide = torch.cat([x[:, :3], 100 * torch.randn(10, 2), x[:, 3:]], 1)
    out = x_wide @ w.T + wide["bias"]
    assert torch.allclose(out, lin(x), atol=1e-5)


def test_kt_actor_critic_student_starts_as_teacher(tmp_path):
    ckpt = _kt_teacher_ckpt(0)
    path = _kt_save(ckpt, tmp_path)
    agent = _kt_student()
    assert kt.build_student("actor-critic", path, agent) is None
    obs, g = _kt_states()
    a_student = agent.act(obs, g)
    # same function as the teacher's own Policy on (o, g_xyz): exactly equal
    a_policy = ddpg.Policy.from_checkpoint(path).act(obs, g[:, :3])
    assert np.array_equal(a_student, a_policy)
    # and equal to an independent float64 forward of the teacher's weights and statistics
    oracle = _kt_teacher_actor_np(ckpt, obs, g[:, :3])
    assert np.max(np.abs(a_student - oracle)) < 1e-5
    # changing only the quaternion of the goal leaves the action unchanged
    g_rot = g.copy()
    g_rot[:, 3:] = np.roll(g[:, 3:], 1, axis=0)
    assert np.array_equal(agent.act(obs, g_rot), a_student)
    # critic: Q_student(o, g, a) = Q_teacher(o, g_xyz, a)
    a = np.random.default_rng(3).uniform(-0.397, 0.397, (len(obs), 9))
    q = _kt_student_q(agent, obs, g, a)
    q_oracle = _kt_teacher_critic_np(ckpt, obs, g[:, :3], a)
    assert np.max(np.abs(q - q_oracle)) < 1e-4 * max(1.0, np.abs(q_oracle).max())
    # targets are copies; optimizers fresh and bound to the student's own parameters
    for net, tgt in ((agent.actor, agent.actor_target), (agent.critic, agent.critic_target)):
        for k, v in net.state_dict().items():
            assert torch.equal(v, tgt.state_dict()[k])
    assert agent.actor_optim.param_groups[0]["params"][0] is agent.actor.net[0].weight
    assert agent.actor_optim.state_dict()["state"] == {}
    # full normalizer state carried for shared inputs; quaternion dims fresh
    assert np.array_equal(agent.o_norm.total_count, ckpt["o_norm"]["count"])
    assert np.array_equal(agent.o_norm.total_sum, ckpt["o_norm"]["sum"])
    assert np.array_equal(agent.g_norm.total_sumsq[:3], ckpt["g_norm"]["sumsq"])
    assert np.array_equal(agent.g_norm.total_count, np.r_[ckpt["g_norm"]["count"], [1, 1, 1, 1]])
    assert (np.array_equal(agent.g_norm.total_sum[3:], np.zeros(4))
            and np.array_equal(agent.g_norm.mean[3:], np.zeros(4)))
    assert all(kt.network_origin(agent, ckpt).values())


def test_kt_actor_mode_keeps_fresh_critic(tmp_path):
    ckpt = _kt_teacher_ckpt(0)
    agent = _kt_student()
    fresh_critic = {k: v.clone() for k, v in agent.critic.state_dict().items()}
    kt.build_student("actor", _kt_save(ckpt, tmp_path), agent)
    obs, g = _kt_states(100)
    assert np.max(np.abs(agent.act(obs, g) - _kt_teacher_actor_np(ckpt, obs, g[:, :3]))) < 1e-5
    for k, v in agent.critic.state_dict().items():
        assert torch.equal(v, fresh_critic[k]) and torch.equal(v, agent.critic_target.state_dict()[k])
    a = np.random.default_rng(4).uniform(-0.397, 0.397, (len(obs), 9))
    q = _kt_student_q(agent, obs, g, a)
    assert np.max(np.abs(q - _kt_teacher_critic_np(ckpt, obs, g[:, :3], a))) > 1e-3
    origin = kt.network_origin(agent, ckpt)
    assert origin["actor"] and origin["actor_target"] and origin["o_norm"] and origin["g_norm"]
    assert not origin["critic"] and not origin["critic_target"]


def test_kt_collect_teacher_drives_with_g_xyz_and_student_stays_fresh(tmp_path):
    ckpt = _kt_teacher_ckpt(0)
    agent = _kt_student()
    before = ddpg.parameters_fingerprint(agent)
    teacher = kt.build_student("collect", _kt_save(ckpt, tmp_path), agent)
    assert np.array_equal(ddpg.parameters_fingerprint(agent), before)
    assert (np.array_equal(agent.o_norm.total_count, np.ones(41))
            and np.array_equal(agent.g_norm.mean, np.zeros(7)))
    obs, g = _kt_states(100)
    oracle = _kt_teacher_actor_np(ckpt, obs, g[:, :3])
    assert np.max(np.abs(teacher.act(obs, g) - oracle)) < 1e-5
    assert np.max(np.abs(teacher({"observation": obs[0], "desired_goal": g[0]}) - oracle[0])) < 1e-5
    rng = np.random.default_rng(5)
    assert np.array_equal(teacher.act(obs, g, explore=True, noise_eps=0.0, random_eps=0.0, rng=rng),
                          teacher.act(obs, g))
    a = teacher.act(obs, g, explore=True, noise_eps=0.3, random_eps=0.0, rng=rng)
    assert np.all(np.abs(a) <= 0.397) and 0.05 < np.std(a - oracle) < 0.15  # 0.3 * 0.397 = 0.119, clipped
    a = teacher.act(obs, g, explore=True, noise_eps=0.0, random_eps=1.0, rng=rng)
    assert np.all(np.abs(a) <= 0.397) and abs(np.var(a) - 0.397 ** 2 / 3) < 0.01  # U(-m, m) variance
    # the teacher never learns: its normalizer is its own and fixed
    assert teacher.policy.g_norm.size == 3


def test_kt_scratch_shares_nothing(tmp_path):
    ckpt = _kt_teacher_ckpt(0)
    agent = _kt_student()
    assert kt.build_student("scratch", _kt_save(ckpt, tmp_path), agent) is None
    assert kt.build_student("scratch", None, agent) is None
    wide = {**kt.widen_network(ckpt["actor"], 44, 4), **{"c" + k: v for k, v in
                                                         kt.widen_network(ckpt["critic"], 44, 4).items()}}
    teacher_tensors = list(wide.values())
    for net in (agent.actor, agent.critic, agent.actor_target, agent.critic_target):
        for v in net.state_dict().values():
            assert not any(v.shape == t.shape and torch.equal(v, t) for t in teacher_tensors)
    assert np.array_equal(agent.o_norm.total_count, np.ones(41))
    assert not any(kt.network_origin(agent, ckpt).values())


def _kt_p_ref(e):
    """COLLECT teacher probability of the reference code (README, Knowledge transfer), written out."""
    if e < 50:
        return 0.9
    if e < 100:
        return 0.9 - (e - 50) * 0.8 / 50
    if e < 200:
        return 0.1
    return 0.0


def test_kt_teacher_probability_follows_reference_schedule():
    epochs = np.arange(0, 501)
    assert np.allclose(kt.teacher_probability(epochs), [_kt_p_ref(e) for e in epochs], atol=1e-12)
    assert kt.teacher_probability(99) == pytest.approx(0.116)
    assert kt.teacher_probability(75) == pytest.approx(0.5)
    assert kt.teacher_probability(200) == 0.0


def test_kt_teacher_episode_share_matches_schedule():
    rng = np.random.default_rng(6)
    n = 600
    for epoch in (0, 60, 75, 99, 150, 300):
        p = _kt_p_ref(epoch)
        teacher, det = kt.teacher_episodes(epoch, n, rng)
        assert teacher.shape == (n,) and teacher.dtype == bool and np.all(teacher[det])
        sigma = np.sqrt(p * (1 - p) / n)
        assert abs(teacher.mean() - p) <= 4 * sigma + 1e-12
    teacher, det = kt.teacher_episodes(0, 8000, rng)  # 5% of teacher episodes are deterministic
    share = det.sum() / teacher.sum()
    assert abs(share - 0.05) < 4 * np.sqrt(0.05 * 0.95 / teacher.sum())


def test_kt_exploration_noise_decays_over_50_epochs_in_every_mode():
    for mode in kt.MODES:
        cfg = SimpleNamespace(noise_eps=0.2, random_eps=0.3, kt=mode)
        assert kt.exploration_noise(0, cfg) == pytest.approx((0.3, 0.4))
        assert kt.exploration_noise(25, cfg) == pytest.approx((0.25, 0.35))
        assert kt.exploration_noise(10, cfg) == pytest.approx((0.3 - 0.1 * 10 / 50, 0.4 - 0.1 * 10 / 50))
        assert kt.exploration_noise(50, cfg) == pytest.approx((0.2, 0.3))
        assert kt.exploration_noise(400, cfg) == pytest.approx((0.2, 0.3))
    cfg = SimpleNamespace(noise_eps=0.15, random_eps=0.3, kt="actor")
    assert kt.exploration_noise(25, cfg) == pytest.approx((0.225, 0.35))
    assert kt.exploration_noise(5, SimpleNamespace(noise_eps=0.2, random_eps=0.3, kt=None)) == (0.2, 0.3)
    off = SimpleNamespace(noise_eps=0.2, random_eps=0.3, kt="collect", kt_early_noise=False)
    assert kt.exploration_noise(0, off) == (0.2, 0.3)


def test_kt_discard_normalizer_is_reference_behaviour(tmp_path):
    ckpt = _kt_teacher_ckpt(0)
    agent = _kt_student()
    kt.build_student("actor-critic", ckpt, agent, kt.KTSettings(carry_normalizer=False))
    obs, g = _kt_states(50)
    assert np.max(np.abs(agent.act(obs, g) - _kt_teacher_actor_np(ckpt, obs, g[:, :3]))) < 1e-5
    assert np.array_equal(agent.o_norm.total_count, np.ones(41))  # sums not carried
    data = np.random.default_rng(7).normal(1.0, 0.5, (90, 41))
    agent.o_norm.update(data)
    agent.o_norm.recompute_stats()
    assert np.allclose(agent.o_norm.mean, data.sum(0) / (1 + 90))  # the student's data replaces them


def _kt_refusal(ckpt, tmp_path, capsys, *words):
    path = _kt_save(ckpt, tmp_path, "bad.pt")
    with pytest.raises(ddpg.UsageError) as e:
        kt.build_student("actor-critic", path, _kt_student())
    msg = str(e.value)
    assert msg.endswith(".") and "\n" not in msg and msg.count(". ") == 0
    for w in words:
        assert w in msg
    with pytest.raises(SystemExit) as ex:  # CLI: exit 2 with the same sentence
        kt.main([path, "--source", "random"])
    assert ex.value.code == 2 and msg in capsys.readouterr().err
    return path


@pytest.mark.slow
def test_kt_refuses_mismatched_or_wrong_task_teacher(tmp_path, capsys):
    path = _kt_refusal(_kt_teacher_ckpt(0, task="pro", goal=7), tmp_path, capsys, "'pro'", "position")
    r = subprocess.run([sys.executable, "kt.py", path], check=False, cwd=_KT_ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "'pro'" in r.stderr
    _kt_refusal(_kt_teacher_ckpt(0, task=None), tmp_path, capsys, "None", "position")
    _kt_refusal(_kt_teacher_ckpt(0, obs=45), tmp_path, capsys, "observation", "45", "41")
    _kt_refusal(_kt_teacher_ckpt(0, act=8), tmp_path, capsys, "action", "8", "9")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ddpg.UsageError):
        kt.load_teacher(str(tmp_path / "junk.pt"))
    with pytest.raises(ddpg.UsageError):
        kt.build_student("teacher-forcing", None, _kt_student())
    with pytest.raises(ddpg.UsageError):
        kt.build_student("actor", None, _kt_student())
    with pytest.raises(ddpg.UsageError):  # the student must be a Pro-task (7-D goal) agent
        kt.build_student("actor", _kt_teacher_ckpt(0), ddpg.DDPG(41, 3, 9, 0.397))


def test_kt_cli_reports_zero_difference_for_transfer_modes(tmp_path):
    path = _kt_save(_kt_teacher_ckpt(0), tmp_path)
    out = io.StringIO()
    with redirect_stdout(out):
        assert kt.main([path, "--source", "random", "--states", "1000"]) == 0
    lines = {ln.split()[0]: ln for ln in out.getvalue().splitlines() if ln.split()[0] in kt.MODES}
    assert set(lines) == set(kt.MODES)
    diff = {m: float(ln.split("=")[1].split()[0]) for m, ln in lines.items()}
    assert diff["actor-critic"] == 0.0 and diff["actor"] == 0.0
    assert diff["collect"] > 0 and diff["scratch"] > 0
    assert "critic=teacher" in lines["actor-critic"] and "critic=fresh" in lines["actor"]
    assert "actor=fresh" in lines["collect"] and "driver=teacher" in lines["collect"]


# kt.py: the scripted lift-and-carry teacher (issue 31)
_KT_LIFT_STEPS = 60  # actions (3 s): reach, grasp and lift by about 2.5 s, then hold
_KT_HOLD_STEPS = 10  # the last actions over which the cube must stay off the floor


def _kt_scripted_run(teacher, e, seed, goal_of_start, steps):
    """One episode of the scripted teacher from the env's seeded training start, the goal a function
    of the start position; returns (goal, the exact cube poses after each action, the last info)."""
    e.reset(seed=seed)
    pose = e.unwrapped.initial_cube_pose
    goal = goal_of_start(np.asarray(pose[0]))
    o, _ = e.reset(seed=seed, options={"trajectory": [(0, goal)], "cube_pose": pose})
    poses = []
    for _ in range(steps):
        o, _, _, _, info = e.step(teacher(o))
        poses.append(e.unwrapped.cube_state())
    return goal, poses, info


def test_kt_scripted_fk_equals_env_tip_positions():
    """pinocchio on the env's URDF, fed q in the env's joint order (env.JOINTS), puts the three tip
    frames where pybullet puts the env's tip links (env.TIP_LINKS), to < 1 mm at random joint positions;
    and its gravity torques g(q) hold the fingers still where zero torque lets them fall."""
    teacher = kt.ScriptedTeacher()
    e = env.make("position")
    e.reset(seed=0)
    cid, fid = e.unwrapped._cid, e.unwrapped._fid
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(env.Q_LOW, env.Q_HIGH)
        for j, qj in zip(env.JOINTS, q):
            pybullet.resetJointState(fid, j, qj, 0.0, physicsClientId=cid)
        want = [pybullet.getLinkState(fid, link, computeForwardKinematics=True, physicsClientId=cid)[4]
                for link in env.TIP_LINKS]
        tips, jacs = teacher.kinematics(q)
        assert np.max(np.abs(tips - np.array(want))) < 1e-3
        assert jacs.shape == (3, 3, 9) and np.all(jacs[0][:, 3:] == 0)  # finger 0 moves its tip only
    drift = {}
    for name, torques in (("gravity", teacher.gravity), ("zero", lambda q: np.zeros(9))):
        o, _ = e.reset(seed=0)
        for _ in range(20):
            o, *_ = e.step(np.clip(torques(o["observation"][:9]), -env.ACTION_MAX, env.ACTION_MAX))
        drift[name] = np.max(np.abs(o["observation"][:9] - env.Q_INIT))
    assert drift["gravity"] < 0.01 < 0.2 < drift["zero"], drift
    e.close()


def test_kt_scripted_reaches_a_3d_goal_within_2_cm():
    """From the RRC start (centre, yaw 0) to a goal 6 cm up and 3 cm aside: after 60 actions the cube
    is within 2 cm of it (the exact simulator pose and info['pos_error']), off the floor, on both
    physics."""
    teacher = kt.ScriptedTeacher()
    for physics in env.PHYSICS_CHOICES:
        e = env.make("position", physics=physics, noisy_reset=False, episode_steps=60, steps_per_goal=60)
        start = np.array(env.RRC_INITIAL_CUBE_POSITION)
        goal = start + [0.03, 0.0, 0.06]
        o, _ = e.reset(seed=0, options={"trajectory": [(0, goal)]})
        for _ in range(60):
            o, _, _, _, info = e.step(teacher(o))
        pos, quat = e.unwrapped.cube_state()
        assert np.linalg.norm(pos - goal) < 0.02 and info["pos_error"] < 0.02 and info["is_success"] == 1.0
        assert env.lowest_corner_height(pos, quat) > env.AIRBORNE_CLEARANCE
        e.close()


def test_kt_scripted_acts_like_a_policy_and_refuses_a_pro_goal(capsys):
    """act / __call__ as a trained policy (9 torques in the action space, ddpg.DDPG.act's exploration
    rule); a Pro-task goal (7-D) is refused in one sentence, by the policy and by the CLIs."""
    teacher = kt.ScriptedTeacher()
    e = env.make("pro")
    o, _ = e.reset(seed=0)
    obs, g = o["observation"], o["desired_goal"][:3]
    a = teacher.act(obs, g)
    assert a.shape == (9,) and a.dtype == np.float32 and np.all(np.abs(a) <= env.ACTION_MAX) and np.any(a)
    assert np.array_equal(teacher({"observation": obs, "desired_goal": g}), a)
    assert np.array_equal(teacher.act(np.stack([obs, obs]), np.stack([g, g])), np.stack([a, a]))
    rng = np.random.default_rng(0)
    assert np.array_equal(teacher.act(obs, g, explore=True, noise_eps=0.0, random_eps=0.0, rng=rng), a)
    rand = np.stack([teacher.act(obs, g, explore=True, noise_eps=0.0, random_eps=1.0, rng=rng)
                     for _ in range(300)])
    assert np.all(np.abs(rand) <= env.ACTION_MAX) and abs(rand.var() - env.ACTION_MAX ** 2 / 3) < 0.005
    for refuse in (lambda: teacher(o), lambda: teacher.act(obs, o["desired_goal"], explore=True, rng=rng)):
        with pytest.raises(ddpg.UsageError) as err:
            refuse()
        msg = str(err.value)
        assert "position only" in msg and msg.endswith(".") and msg.count(". ") == 0 and "\n" not in msg
    e.close()
    assert evaluate.main(["--policy", "scripted", "--task", "pro", "--episodes", "1", "--agent-steps", "1",
                          "--workers", "1"]) == 2
    assert "position only" in capsys.readouterr().err
    with pytest.raises(train.UsageError, match="position task only"):
        train.parse_config(["--preset", "pro-collect", "--teacher", "scripted"])
    with pytest.raises(train.UsageError, match="transfers to the Pro task"):  # other modes stay Pro-only
        train.parse_config(["--preset", "position", "--kt", "actor", "--teacher", "scripted"])
    with pytest.raises(ddpg.UsageError, match="position task only"):
        kt.build_student("collect", kt.SCRIPTED, _kt_student())
    cfg = train.parse_config(["--preset", "position", "--kt", "collect", "--teacher", "scripted"])
    assert (cfg.task, cfg.kt, cfg.teacher) == ("position", "collect", kt.SCRIPTED)


def test_kt_collect_teacher_deterministic_p_reaches_the_teacher_draws():
    """--kt-teacher-deterministic-p sets the share of teacher episodes acted without noise (reference
    0.05): with 1 every teacher episode of kt.teacher_episodes is deterministic, with 0 none is; the
    default draws equal KTSettings()'s; outside [0, 1] it is a one-sentence usage error."""
    base = ["--preset", "position", "--kt", "collect", "--teacher", "scripted"]
    draws = {}
    for p in (None, "0", "1"):
        cfg = train.parse_config(base + ([] if p is None else ["--kt-teacher-deterministic-p", p]))
        draws[p] = kt.teacher_episodes(0, 2000, np.random.default_rng(5), kt.settings_from(cfg))
    ref = kt.teacher_episodes(0, 2000, np.random.default_rng(5), kt.KTSettings())
    assert all(np.array_equal(a, b) for a, b in zip(draws[None], ref))
    teacher, det = draws["1"]
    assert 1600 < teacher.sum() < 2000 and np.array_equal(det, teacher)  # p_teacher 0.9 at epoch 0
    assert draws["0"][0].sum() == teacher.sum() and not draws["0"][1].any()
    assert 40 < draws[None][1].sum() < 140  # about 0.05 x 0.9 x 2000 = 90
    with pytest.raises(train.UsageError, match=r"--kt-teacher-deterministic-p is a probability in \[0, 1\]"):
        train.parse_config(base + ["--kt-teacher-deterministic-p", "1.5"])


@pytest.mark.slow
@pytest.mark.parametrize("physics", env.PHYSICS_CHOICES)
def test_kt_scripted_lifts_and_holds_on_both_physics(physics):
    """From the env's first 10 seeded training starts, the goal 8 cm up above the start: the cube's
    lowest corner (env.lowest_corner_height of the exact simulator pose) is above 1 cm at each of the
    last 10 of 60 actions (lift, then hold) in at least 9, and info['airborne'] agrees at the end."""
    teacher = kt.ScriptedTeacher(physics)
    e = env.make("position", physics=physics, episode_steps=_KT_LIFT_STEPS, steps_per_goal=_KT_LIFT_STEPS)
    held = []
    for seed in range(10):
        _, poses, info = _kt_scripted_run(teacher, e, seed, lambda p: np.r_[p[:2], 0.08], _KT_LIFT_STEPS)
        low = [env.lowest_corner_height(pos, quat) for pos, quat in poses[-_KT_HOLD_STEPS:]]
        held.append(min(low) > env.AIRBORNE_CLEARANCE)
        assert info["airborne"] == float(low[-1] > env.AIRBORNE_CLEARANCE)
    e.close()
    assert sum(held) >= 9, held


@pytest.mark.slow
def test_kt_scripted_collect_on_position_task_stores_teacher_episodes_and_resumes(tmp_path):
    """train.py --preset position --kt collect --teacher scripted: p_teacher at epoch 0 is the reference
    0.9 (a 2-episode epoch has no teacher episode with probability 0.01), so --kt-teacher-p-high 1 makes
    both exploration episodes the teacher's, with the exploration noise off: progress.csv teacher_share
    is 1, the buffer holds 2 + 1 episodes per epoch, and each stored exploration episode's actions are
    the scripted teacher's on its stored observations and goals (the student's test episode's are not).
    A --resume (the teacher rebuilt from config.json) adds an epoch of the same kind."""
    assert kt.teacher_probability(0) == 0.9
    args = ["--preset", "position", "--kt", "collect", "--teacher", "scripted", "--agents", "0",
            "--workers", "1", "--epochs", "1", "--cycles", "1", "--rollouts", "2", "--batches", "1",
            "--test-rollouts", "1", "--batch-size", "32", "--buffer-size", "10000", "--physics", "fast",
            "--kt-teacher-p-high", "1", "--no-kt-early-noise", "--noise-eps", "0", "--random-eps", "0",
            "--name", "sc"]
    r = _train_run(tmp_path, *args, timeout=300)
    assert r.returncode == 0, r.stderr
    r = _train_run(tmp_path, "--resume", str(tmp_path / "sc"), "--epochs", "2", timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "sc" / "config.json").read_text())["teacher"] == kt.SCRIPTED
    rows = _train_progress(tmp_path / "sc")
    assert [(int(row["epoch"]), float(row["teacher_share"])) for row in rows] == [(0, 1.0), (1, 1.0)]
    teacher = kt.ScriptedTeacher(physics="fast")
    for epoch, chunk in enumerate(sorted((tmp_path / "sc" / "buffers" / "worker0").glob("*.npz"))):
        z = np.load(chunk)
        assert list(z["slots"]) == [3 * epoch, 3 * epoch + 1, 3 * epoch + 2]  # 2 exploration + 1 test
        for i, teacher_drove in ((0, True), (1, True), (2, False)):
            again = teacher.act(z["obs"][i, :-1], z["g"][i])  # the stored (float32) observations
            close = np.mean(np.max(np.abs(again - z["actions"][i]), axis=1) < 1e-3)
            assert close > 0.9 if teacher_drove else close < 0.1, (epoch, i, close)


# ================================================================================================
# train.py: workers, runs, failures (issue 3)
# ================================================================================================
_TRAIN_ROOT = Path(train.__file__).resolve().parent
_TRAIN_T = 10  # steps per episode of the tiny env


class _TrainPointEnv(gym.Env):
    """2-D point mass: x' = clip(x + 0.1 a); sparse reward -[||ag - g|| > 0.05]; fixed 10 steps.

    fail_rank / fail_step: the worker with that RANK raises (mode 'raise'), kills itself with
    SIGKILL (mode 'die') or sleeps for an hour (mode 'hang') after fail_step steps; nan_reward:
    compute_reward returns NaN.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, fail_rank=-1, fail_step=0, mode="raise", nan_reward=False, step_sleep=0.0):
        box = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64),
            "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.fail_rank, self.fail_step, self.mode, self.nan_reward = fail_rank, fail_step, mode, nan_reward
        self.step_sleep, self.steps = step_sleep, 0

    def _obs(self):
        return {"observation": np.concatenate([self.x, self.v]), "achieved_goal": self.x.copy(),
                "desired_goal": self.g.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = np.zeros(2), np.zeros(2)
        self.g = self.np_random.uniform(-0.5, 0.5, size=2)
        return self._obs(), {}

    def step(self, action):
        self.steps += 1
        time.sleep(self.step_sleep)
        if int(os.environ.get("RANK", "-1")) == self.fail_rank and self.steps >= self.fail_step:
            if self.mode == "die":
                os.kill(os.getpid(), signal.SIGKILL)
            if self.mode == "hang":
                time.sleep(3600)
            raise ValueError("TrainPoint boom")
        a = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        self.v = 0.1 * a
        self.x = np.clip(self.x + self.v, -1, 1)
        r = float(self.compute_reward(self.x, self.g, None))
        return self._obs(), r, False, False, {"is_success": float(r == 0.0)}

    def compute_reward(self, achieved_goal, desired_goal, info):
        d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        r = -(d > 0.05).astype(np.float64)
        return r * np.nan if self.nan_reward else r


for _id, _kw in {"TrainPoint-v0": {}, "TrainPointRaise-v0": {"fail_rank": 1, "fail_step": 75},
                 "TrainPointDie-v0": {"fail_rank": 1, "fail_step": 25, "mode": "die"},
                 "TrainPointHang-v0": {"fail_rank": 1, "fail_step": 25, "mode": "hang"},
                 "TrainPointNaN-v0": {"nan_reward": True},
                 "TrainPointSlow-v0": {"step_sleep": 0.005}}.items():
    gym.register(_id, entry_point=_TrainPointEnv, max_episode_steps=_TRAIN_T, kwargs=_kw)


_TRAIN_FAIL_WRITES = "TEST_ALL_FAIL_WRITES"
"""Set in a train.py subprocess, this module (imported there by --env-module) makes its writes fail."""


def _train_no_space(*args, **kwargs):
    raise OSError(28, "No space left on device")


def _train_abort_rank1_teardown(*args, **kwargs):
    if os.environ.get("RANK") == "1":
        os.abort()  # SIGABRT, as a C++ std::terminate in gloo's or the interpreter's teardown
    return _train_destroy(*args, **kwargs)


_train_destroy = torch.distributed.destroy_process_group
if os.environ.get(_TRAIN_FAIL_WRITES) == "buffer":
    her.np.savez = _train_no_space
elif os.environ.get(_TRAIN_FAIL_WRITES) == "checkpoint":
    ddpg.save_checkpoint = _train_no_space
elif os.environ.get(_TRAIN_FAIL_WRITES) == "teardown":  # not a write: worker 1 aborts at its end
    torch.distributed.destroy_process_group = _train_abort_rank1_teardown


def _train_subprocess_env():
    """os.environ for a train.py subprocess: this folder importable, no torchrun variables."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parent),
                                                        str(_TRAIN_ROOT)]))
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    return env


def _train_run(tmp_path, *args, launcher=None, timeout=300, fail_writes=None):
    """Run `python train.py ARGS` (or under torchrun) on the tiny env; returns CompletedProcess.
    fail_writes: 'buffer' or 'checkpoint' makes those writes raise OSError in the workers;
    'teardown' makes worker 1 abort (SIGABRT) in destroy_process_group, after its run is saved."""
    env = _train_subprocess_env()
    if fail_writes:
        env[_TRAIN_FAIL_WRITES] = fail_writes
    cmd = (launcher or [sys.executable]) + [str(_TRAIN_ROOT / "train.py"), "--run-dir", str(tmp_path),
                                            "--no-tensorboard", *args]
    return subprocess.run(cmd, cwd=_TRAIN_ROOT, env=env, capture_output=True, text=True, timeout=timeout,
                          check=False)


_TRAIN_TINY = ["--env-id", "TrainPoint-v0", "--env-module", __name__, "--cycles", "3", "--batches",
               "4", "--rollouts", "2", "--test-rollouts", "1", "--batch-size", "32", "--buffer-size",
               "5000", "--agents", "0"]  # one agent per worker: the settings are per worker


def _train_load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _train_progress(run):
    with open(run / "progress.csv") as f:
        return list(csv.DictReader(f))


def _train_assert_same_agent(a, b):
    for net in ("actor", "critic", "actor_target", "critic_target"):
        assert a[net].keys() == b[net].keys()
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), f"{net}.{k} differs between workers"
    for norm in ("o_norm", "g_norm"):
        for k in ("sum", "sumsq", "count", "mean", "std"):
            np.testing.assert_array_equal(np.asarray(a[norm][k]), np.asarray(b[norm][k]))


@pytest.mark.slow
def test_train_two_workers_identical_and_files(tmp_path):
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "2", "--epochs", "2", "--name", "two",
                   "--save-worker-states")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "two"
    w0, w1 = _train_load(run / "worker0.pt"), _train_load(run / "worker1.pt")
    _train_assert_same_agent(w0, w1)
    # the two workers did see different data: their env / numpy RNG streams differ (seed + rank)
    ck = _train_load(run / "checkpoint.pt")
    states = ck["rng"]["workers"]
    assert len(states) == 2 and states[0]["numpy_generator"] != states[1]["numpy_generator"]
    # the saved checkpoint is the agent of the last epoch, loadable with weights_only=True
    assert ck["format"] == "ddpg-her-v1" and ck["epoch"] == 1 and ck["env_id"] == "TrainPoint-v0"
    assert ck["dims"] == {"obs": 4, "goal": 2, "action": 2} and ck["max_action"] == 1.0
    _train_assert_same_agent(ck, w0)
    assert {"actor_optim", "critic_optim", "o_norm", "g_norm"} <= set(ck)
    # 2 epochs x 3 cycles x 4 updates Adam steps were taken (optimizer state is in the checkpoint)
    assert all(int(s["step"]) == 2 * 3 * 4 for s in ck["actor_optim"]["state"].values())
    # normalizer counts: 1 + per-epoch (3 cycles + 1 test) x T sampled transitions, on every dim
    np.testing.assert_allclose(np.asarray(ck["o_norm"]["count"]), 1 + 2 * 4 * _TRAIN_T)
    rows = _train_progress(run)
    assert [int(x["epoch"]) for x in rows] == [0, 1]
    per_epoch = (3 * 2 + 1) * _TRAIN_T * 2  # (cycles x rollouts + test) x T x workers
    assert [int(x["env_steps"]) for x in rows] == [per_epoch, 2 * per_epoch]
    for k in ("wall_time", "success_rate", "test_score", "actor_loss", "critic_loss", "q_mean"):
        assert np.isfinite(float(rows[-1][k])), k
    assert 0.0 <= float(rows[-1]["success_rate"]) <= 1.0
    assert (run / "best.pt").exists()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["workers"] == 2 and cfg["epochs"] == 2 and cfg["env_id"] == "TrainPoint-v0"


@pytest.mark.slow
def test_train_torchrun_grads_sync_identical(tmp_path):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    r = _train_run(tmp_path, *_TRAIN_TINY, "--epochs", "1", "--name", "tr", "--sync", "grads",
                   "--save-worker-states", launcher=launcher)
    assert r.returncode == 0, r.stderr
    run = tmp_path / "tr"
    _train_assert_same_agent(_train_load(run / "worker0.pt"), _train_load(run / "worker1.pt"))
    rows = _train_progress(run)
    assert int(rows[0]["env_steps"]) == (3 * 2 + 1) * _TRAIN_T * 2


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_train_agents_8_data_flow_counted_on_1_and_2_workers(tmp_path, workers):
    """--agents 8 (per agent: 2 rollouts, batch 32, 1 test episode, 5000 transitions) on 1 and on 2
    workers: per cycle 16 exploration episodes stored in all, each update one Adam step on 256
    samples in all, 8 test episodes per epoch, 40,000 transitions of replay in all. Counted in the
    run: progress.csv's columns (from the batches and episodes), the episodes in the stored buffer
    files and their capacity, and the Adam step count (one per update, not one per agent)."""
    r = _train_run(tmp_path, *_TRAIN_TINY, "--agents", "8", "--workers", str(workers), "--epochs", "1",
                   "--name", "a8", "--save-worker-states")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "a8"
    row = _train_progress(run)[0]
    cycles, batches = 3, 4
    assert float(row["episodes_per_cycle"]) == 8 * 2
    assert float(row["samples_per_update"]) == 8 * 32
    assert float(row["test_episodes"]) == 8 * 1
    assert float(row["buffer_capacity"]) == 8 * 5000
    assert int(row["env_steps"]) == (cycles * 16 + 8) * _TRAIN_T
    stored = capacity = 0
    for rank in range(workers):
        folder = run / "buffers" / f"worker{rank}"
        capacity += json.loads((folder / "meta.json").read_text())["capacity"] * _TRAIN_T
        for f in folder.glob("*.npz"):
            with np.load(f) as z:
                stored += len(z["slots"])
    assert stored == cycles * 16 + 8 and capacity == 8 * 5000
    ck = _train_load(run / "worker0.pt")
    assert all(int(s["step"]) == cycles * batches for s in ck["actor_optim"]["state"].values())
    assert json.loads((run / "config.json").read_text())["agents"] == 8
    if workers == 2:
        _train_assert_same_agent(ck, _train_load(run / "worker1.pt"))


def test_train_agents_refused_when_the_workers_do_not_divide_them_or_sync_is_params(capsys):
    for args, words in ((["--agents", "8", "--workers", "3"], ("--agents 8", "3 workers")),
                        (["--agents", "8", "--sync", "params"], ("--sync grads",)),
                        (["--agents", "-1"], ("--agents must be >= 0",))):
        assert train.main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and all(w in err[0] for w in words), err
    # every preset runs the paper's 8 agents, on the most cores that divide 8; --agents 0 as before
    for name in train.PRESETS:
        cfg = train.parse_config(["--preset", name, "--init-from", "pretrained/position.pt"]
                                 if name == "dr-tune" else ["--preset", name, "--teacher",
                                                            "pretrained/position.pt"]
                                 if name.startswith("pro-") and name != "pro-scratch" else ["--preset", name])
        assert (cfg.agents, cfg.sync) == (8, "grads") and 8 % cfg.workers == 0, name
        assert cfg.workers == max(d for d in (1, 2, 4, 8) if d <= (os.cpu_count() or 1))
    cfg = train.parse_config(["--agents", "0"])
    assert (cfg.agents, cfg.sync, cfg.workers) == (0, "params", os.cpu_count())
    assert train.data_flow(train.parse_config([]), 2) == (8, 1024, 40, 4_000_000)  # the issue's numbers


def _agents_step_worker(rank, world, init_file, out_dir):
    """One of `world` gloo workers: rank's share of a fixed batch, one --sync grads update."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        agent = _ddpg_agent(seed=0, sync="grads")
        batch = _ddpg_batch(np.random.default_rng(7), B=128)
        batch["g_next"] = batch["g"]
        share = len(batch["r"]) // world
        agent.update({k: v[rank * share:(rank + 1) * share] for k, v in batch.items()})
        np.save(os.path.join(out_dir, f"rank{rank}.npy"), ddpg.parameters_fingerprint(agent))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_train_agents_same_adam_step_on_1_and_on_2_workers(tmp_path):
    """N agents' samples on 1 worker (one batch of all of them) and split over 2 workers (half each,
    gradients averaged) take the same Adam step; control: half the samples alone step elsewhere."""
    mp.start_processes(_agents_step_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2,
                       join=True, start_method="spawn")
    two = [np.load(tmp_path / f"rank{r}.npy") for r in (0, 1)]
    np.testing.assert_array_equal(two[0], two[1])
    batch = _ddpg_batch(np.random.default_rng(7), B=128)
    batch["g_next"] = batch["g"]
    one, half = _ddpg_agent(seed=0, sync="grads"), _ddpg_agent(seed=0, sync="grads")
    start = ddpg.parameters_fingerprint(one)
    one.update(batch)
    half.update({k: v[:64] for k, v in batch.items()})
    step = ddpg.parameters_fingerprint(one) - start
    np.testing.assert_allclose(two[0] - start, step, rtol=1e-4, atol=1e-6)
    assert np.abs(ddpg.parameters_fingerprint(half) - start - step).max() > 1e-4


@pytest.mark.slow
def test_train_resume_continues(tmp_path):
    # first part from python (train.main with a Config), the continuation from the command line
    cfg = train.Config(env_id="TrainPoint-v0", env_module=__name__, cycles=3, batches=4, rollouts=2,
                       test_rollouts=1, batch_size=32, buffer_size=5000, workers=1, epochs=1,
                       name="res", run_dir=str(tmp_path), tensorboard=False)
    assert train.main(cfg) == 0
    run = tmp_path / "res"
    first = _train_load(run / "checkpoint.pt")
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", "3", "--keep-epochs", "1, 2,9")
    assert r.returncode == 0, r.stderr
    ck = _train_load(run / "checkpoint.pt")
    assert ck["epoch"] == 2
    # --keep-epochs: copies at epochs 1 and 2 (9 never came; epoch 0 ran without the flag)
    assert sorted(p.name for p in run.glob("checkpoint-e*.pt")) == ["checkpoint-e1.pt", "checkpoint-e2.pt"]
    assert _train_load(run / "checkpoint-e1.pt")["epoch"] == 1
    _train_assert_same_agent(_train_load(run / "checkpoint-e2.pt"), ck)
    rows = _train_progress(run)
    assert [int(x["epoch"]) for x in rows] == [0, 1, 2]
    assert [int(x["env_steps"]) for x in rows] == [70, 140, 210]
    # Adam continued from the saved state: 3 epochs x 3 cycles x 4 updates in total
    assert all(int(s["step"]) == 3 * 3 * 4 for s in ck["actor_optim"]["state"].values())
    assert float(np.asarray(ck["o_norm"]["count"])[0]) == 1 + 3 * 4 * _TRAIN_T
    assert not torch.equal(ck["actor"]["net.0.weight"], first["actor"]["net.0.weight"])
    saved = json.loads((run / "config.json").read_text())
    assert saved["epochs"] == 3 and saved["keep_epochs"] == "1, 2,9"  # kept for the next resume


_TRAIN_SLOW = [a if a != "TrainPoint-v0" else "TrainPointSlow-v0" for a in _TRAIN_TINY]
_TRAIN_SLOW[_TRAIN_SLOW.index("--cycles") + 1] = "20"  # 41 episodes of 10 steps x 5 ms: ~2-3 s per epoch


def _train_popen(tmp_path, *args, **popen_kw):
    env = _train_subprocess_env()
    return subprocess.Popen([sys.executable, str(_TRAIN_ROOT / "train.py"), "--run-dir", str(tmp_path),
                             "--no-tensorboard", *args], cwd=_TRAIN_ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **popen_kw)


def _wait_for_first_epoch(run, timeout=120):
    """Wait until the run has written progress.csv (epoch 0 done), at most `timeout` seconds."""
    deadline = time.time() + timeout
    while not (run / "progress.csv").exists() and time.time() < deadline:
        time.sleep(0.1)


@pytest.mark.slow
def test_train_sigterm_mid_epoch_stops_cleanly_and_resume_keeps_the_buffer(tmp_path):
    run = tmp_path / "stop"
    proc = _train_popen(tmp_path, *_TRAIN_SLOW, "--workers", "2", "--epochs", "100", "--name", "stop")
    _wait_for_first_epoch(run)
    time.sleep(1.0)  # well inside epoch 1
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert time.time() - t0 < 30
    ck = _train_load(run / "checkpoint.pt")
    done = ck["epoch"] + 1  # epochs whose checkpoint and buffers were written
    assert 1 <= done < 100
    assert out.strip().splitlines()[-1] == (f"stopped by SIGTERM: {run / 'checkpoint.pt'} and the replay "
                                            f"buffers hold epoch {done - 1}; continue with: python "
                                            f"train.py --resume {run}"), out
    per_worker = 20 * 2 + 1  # episodes per epoch and worker: cycles x rollouts + test
    chunk0 = {r: dict(np.load(run / "buffers" / f"worker{r}" / f"{her.CHUNK}00000.npz")) for r in (0, 1)}
    assert all(len(chunk0[r]["slots"]) == per_worker for r in (0, 1))
    assert not np.array_equal(chunk0[0]["obs"], chunk0[1]["obs"])  # each worker its own experience
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", str(done + 1), timeout=300)
    assert r.returncode == 0, r.stderr
    for rank in (0, 1):
        assert f"worker {rank}: restored {done * per_worker} episodes" in r.stdout, r.stdout
        buf = her.ReplayBuffer(_TRAIN_T, 4, 2, 2, size=5000)
        n, _ = her.load_buffer(buf, run / "buffers" / f"worker{rank}", done, her.buffer_meta(
            buf, task="TrainPointSlow-v0"))
        assert n == (done + 1) * per_worker  # the restored episodes plus one new epoch
        for k in her.KEYS:  # epoch 0's episodes are still there, unchanged, after the resume
            np.testing.assert_array_equal(buf.data[k][:per_worker], chunk0[rank][k])


@pytest.mark.slow
def test_train_sigint_stops_cleanly_when_started_with_sigint_ignored(tmp_path):
    """`nohup python train.py ... &` from a script starts the parent with SIGINT ignored (POSIX: a
    background job of a shell without job control); `kill -INT` must still stop it cleanly."""
    def ignore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    run = tmp_path / "bg"
    proc = _train_popen(tmp_path, *_TRAIN_SLOW, "--workers", "2", "--epochs", "100", "--name", "bg",
                        preexec_fn=ignore_sigint)
    _wait_for_first_epoch(run)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("SIGINT was ignored: the run went on for 90 s")
    assert proc.returncode == 0, err
    done = _train_load(run / "checkpoint.pt")["epoch"]
    assert out.strip().splitlines()[-1] == (f"stopped by SIGINT: {run / 'checkpoint.pt'} and the replay "
                                            f"buffers hold epoch {done}; continue with: python "
                                            f"train.py --resume {run}"), out


@pytest.mark.slow
def test_train_damaged_buffer_chunk_resumes_with_one_sentence_and_logs_have_no_carriage_returns(tmp_path):
    """The issue's case: 2 workers, worker 1's chunk cut to 3/4 of its size, then --resume: exit 0,
    worker 1 names the skipped file and restores nothing of it, worker 0 restores all; output that
    is not a terminal (pipes here, as nohup or CI) has progress lines but no carriage returns."""
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "2", "--epochs", "1", "--name", "dmg")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "dmg"
    chunk = run / "buffers" / "worker1" / f"{her.CHUNK}00000.npz"
    _her_damage(chunk, "truncated")
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", "2")
    assert r.returncode == 0, r.stderr
    out = r.stdout + r.stderr
    assert "worker 0: restored 7 episodes" in out
    assert (f"worker 1: skipped damaged {chunk} (not a readable archive); nothing else was readable, "
            "so it refills.") in out, out
    assert "Traceback" not in out and "\r" not in out
    assert "dmg: 3/3 cycles after" in r.stderr  # the progress line at the end of the run
    assert _train_load(run / "checkpoint.pt")["epoch"] == 1


@pytest.mark.slow
def test_train_refill_episodes_fill_a_lost_buffer_before_the_first_update(tmp_path):
    """--resume --refill-episodes 12 with the buffer folder gone: 6 rounds of 2 exploration episodes
    (stored, counted in env_steps) before epoch 1; with the buffer present nothing is refilled."""
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "1", "--epochs", "1", "--name", "refill")
    assert r.returncode == 0, r.stderr
    run = tmp_path / "refill"
    shutil.rmtree(run / "buffers")
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", "2", "--refill-episodes", "12")
    assert r.returncode == 0, r.stderr
    assert "refilling the replay buffers: 12 exploration episodes per worker" in r.stdout, r.stdout
    assert [int(x["env_steps"]) for x in _train_progress(run)] == [70, 70 + 12 * _TRAIN_T + 70]
    buf = her.ReplayBuffer(_TRAIN_T, 4, 2, 2, size=5000)
    meta = her.buffer_meta(buf, task="TrainPoint-v0")
    assert her.load_buffer(buf, run / "buffers" / "worker0", 1, meta)[0] == 12 + 7  # refill + epoch 1
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", "3", "--refill-episodes", "12")
    assert r.returncode == 0 and "refilling" not in r.stdout, r.stdout  # 19 episodes restored


@pytest.mark.slow
def test_train_failed_writes_buffer_warns_and_goes_on_checkpoint_stops_in_one_sentence(tmp_path):
    """No space for the replay buffer: one warning line per worker and epoch, the run finishes.
    No space for the checkpoint: the run stops with exit code 1 and one sentence, no traceback."""
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "1", "--epochs", "2", "--name", "nobuf",
                   fail_writes="buffer")
    assert r.returncode == 0, r.stderr
    warning = (f"worker 0: could not save the replay buffer to {tmp_path / 'nobuf' / 'buffers' / 'worker0'} "
               "(No space left on device); training goes on and the next epoch tries to save again.")
    assert r.stdout.count(warning) == 2, r.stdout
    assert _train_load(tmp_path / "nobuf" / "checkpoint.pt")["epoch"] == 1
    assert not list((tmp_path / "nobuf" / "buffers" / "worker0").glob("*.npz"))
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "1", "--epochs", "2", "--name", "nockpt",
                   fail_writes="checkpoint")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"train.py: worker 0 failed: CheckpointError: could not write "
                           f"{tmp_path / 'nockpt' / 'checkpoint.pt'} (No space left on device), so the run "
                           "stopped; the previous checkpoint is intact"), last
    assert not (tmp_path / "nockpt" / "checkpoint.pt").exists()


class _TrainDropStart(gym.Wrapper):
    """Every episode starts with the cube released at 8 cm (see test_env_lifted_flag_from_a_dropped_cube)."""

    def reset(self, **kwargs):
        return self.env.reset(options={"cube_pose": ((0.02, 0.0, 0.08), (0.0, 0.0, 0.0, 1.0))})


def test_train_rollout_lift_metrics_from_a_dropped_cube():
    """lifted_any / lifted_last of train.rollout: a dropped cube is lifted at step 1 only; a cube
    resting on the floor never."""
    zero = SimpleNamespace(act=lambda o, g, **kw: np.zeros(9, np.float32))
    for wrap, want in ((_TrainDropStart, (1.0, 0.0)), (lambda e: e, (0.0, 0.0))):
        e = wrap(env.make("position", physics="fast", episode_steps=4))
        _, st = train.rollout(e, zero, 2, 4, False, (0.0, 0.0), np.random.default_rng(0), train.Clock())
        assert (list(st["lifted_any"]), list(st["lifted_last"])) == ([want[0]] * 2, [want[1]] * 2)
        assert (list(st["airborne_any"]), list(st["airborne_last"])) == ([want[0]] * 2, [want[1]] * 2)


def test_train_rollout_reward_terms_are_eq_3_to_5_summed_over_the_episode():
    """reward_pos / reward_ori / reward_pose of train.rollout (the KT figure's panels), against Eq. 3-5
    written out here on the episode's own achieved goals ag_(t+1) and goals g_t (scipy angles)."""
    rng = np.random.default_rng(0)
    shaky = SimpleNamespace(act=lambda o, g, **kw: rng.uniform(-0.3, 0.3, 9).astype(np.float32))
    e = env.make("pro", physics="fast", episode_steps=12, steps_per_goal=4)
    e.reset(seed=3)
    ep, st = train.rollout(e, shaky, 2, 12, False, (0.0, 0.0), np.random.default_rng(0), train.Clock())
    for i in range(2):
        ag, g = ep["ag"][i, 1:].astype(np.float64), ep["g"][i].astype(np.float64)
        r_xy = -(np.linalg.norm(ag[:, :2] - g[:, :2], axis=1) > 0.02).astype(float)
        dz = g[:, 2] - ag[:, 2]
        r_z = np.where(dz > 0, -20 * np.abs(dz), -10 * np.abs(dz))
        angle = (Rotation.from_quat(g[:, 3:]).inv() * Rotation.from_quat(ag[:, 3:])).magnitude()
        r_ori = -(angle > 0.384).astype(float)
        assert st["reward_pos"][i] == pytest.approx((r_xy + r_z).sum(), abs=1e-4)  # float32 episode arrays
        assert st["reward_ori"][i] == r_ori.sum()
        assert st["reward_pose"][i] == pytest.approx(st["reward_pos"][i] + st["reward_ori"][i])


@pytest.mark.slow
def test_train_start_yaw_walk_goes_on_after_resume_and_progress_has_lift_columns(tmp_path):
    """--start-yaw-walk: the walk's z is saved with each checkpoint and restored on --resume (set
    to 1e6 in the checkpoint, it is 1e6 +- a few N(0, 1) steps one short epoch later)."""
    short = ["--quick", "--physics", "fast", "--workers", "1", "--cycles", "1", "--batches", "1",
             "--rollouts", "1", "--test-rollouts", "1", "--agents", "0"]
    r = _train_run(tmp_path, *short, "--epochs", "1", "--start-yaw-walk", "--name", "yaw", timeout=300)
    assert r.returncode == 0, r.stderr
    run = tmp_path / "yaw"
    ck = ddpg.load_checkpoint(run / "checkpoint.pt")
    z0 = ck["rng"]["workers"][0]["start_yaw_z"]
    assert z0 != 0.0 and ck["config"]["start_yaw_walk"] is True
    ck["rng"]["workers"][0]["start_yaw_z"] = 1e6
    ddpg.save_checkpoint(run / "checkpoint.pt", ck)
    r = _train_run(tmp_path, "--resume", str(run), "--epochs", "2", timeout=300)
    assert r.returncode == 0, r.stderr
    z1 = ddpg.load_checkpoint(run / "checkpoint.pt")["rng"]["workers"][0]["start_yaw_z"]
    assert 0 < abs(z1 - 1e6) < 20  # 2 resets: |sum of 2 N(0, 1)| < 20
    rows = _train_progress(run)
    assert all(r["lifted_any"] in ("0.0", "1.0") and r["lifted_last"] in ("0.0", "1.0") for r in rows)


@pytest.mark.slow
def test_train_hours_limit_stops_after_the_epoch_that_fits(tmp_path):
    r = _train_run(tmp_path, *_TRAIN_SLOW, "--workers", "1", "--epochs", "100", "--name", "hrs",
                   "--hours", "0.01")  # 36 s: start-up and several ~2 s epochs
    assert r.returncode == 0, r.stderr
    done = len(_train_progress(tmp_path / "hrs"))
    assert 1 <= done < 100 and "run finished" not in r.stdout
    assert f"stopped by the deadline at epoch {done} cycle 0" in r.stdout, r.stdout
    assert _train_load(tmp_path / "hrs" / "checkpoint.pt")["epoch"] == done - 1


@pytest.mark.slow
def test_train_worker_raising_stops_run(tmp_path):
    args = [a if a != "TrainPoint-v0" else "TrainPointRaise-v0" for a in _TRAIN_TINY]
    r = _train_run(tmp_path, *args, "--workers", "2", "--epochs", "50", "--name", "boom", timeout=300)
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert "worker 1 failed" in last and "TrainPoint boom" in last, r.stderr
    # the failure came after epoch 0 (70 steps per worker and epoch): its checkpoint is intact
    ck = _train_load(tmp_path / "boom" / "checkpoint.pt")
    assert ck["epoch"] == 0


@pytest.mark.slow
def test_train_worker_crash_after_its_run_is_saved_is_a_note_not_a_failure(tmp_path):
    """A worker that dies in teardown (gloo's destroy_process_group, the interpreter's exit), after
    its last epoch's checkpoint and buffers are saved, does not fail the run: exit 0, a note names
    the worker and the signal, and the saved run resumes with every buffer."""
    r = _train_run(tmp_path, *_TRAIN_TINY, "--workers", "2", "--epochs", "1", "--name", "abrt",
                   fail_writes="teardown")
    assert r.returncode == 0, r.stderr
    assert "worker 1 crashed (signal SIGABRT) while shutting down" in r.stderr, r.stderr
    assert "worker 0 crashed" not in r.stderr
    assert _train_load(tmp_path / "abrt" / "checkpoint.pt")["epoch"] == 0
    r = _train_run(tmp_path, "--resume", str(tmp_path / "abrt"), "--epochs", "2")
    assert r.returncode == 0, r.stderr
    for rank in (0, 1):  # 3 cycles x 2 rollouts + 1 test episode per worker
        assert f"worker {rank}: restored 7 episodes" in r.stdout, r.stdout


@pytest.mark.slow
@pytest.mark.parametrize("env_id, flags, cause", [
    ("TrainPointDie-v0", [], "worker 1 died (signal SIGKILL)"),
    ("TrainPointHang-v0", ["--timeout", "5"], "worker 1 stopped responding"),
    ("TrainPointNaN-v0", [], "critic_loss became nan"),
])
def test_train_failing_worker_stops_run_naming_the_cause(tmp_path, env_id, flags, cause):
    """A worker that dies, hangs or meets a NaN loss stops the whole run with exit 1 and one last
    line naming the cause (a NaN stops before the first checkpoint is written)."""
    args = [a if a != "TrainPoint-v0" else env_id for a in _TRAIN_TINY]
    r = _train_run(tmp_path, *args, "--workers", "2", "--epochs", "5", "--name", "fail", *flags,
                   timeout=300)
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert cause in last and "worker" in last, r.stderr
    if "nan" in cause:
        assert not (tmp_path / "fail" / "checkpoint.pt").exists()


@pytest.mark.slow
def test_train_bad_flag_exits_2_without_traceback(tmp_path):
    r = _train_run(tmp_path, "--epochs", "abc", timeout=300)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: error:") and "Traceback" not in r.stderr


@pytest.mark.parametrize("kind", ["flag", "init_from", "resume", "resume_dir", "teacher", "dr_tune", "keep",
                                  "keep_late"])
def test_train_usage_errors_exit_2(tmp_path, capsys, kind):
    """Each user error ends in one 'train.py: error:' line, exit 2, before a run starts; keep_late:
    --keep-epochs 25 with --epochs 25 (epochs 0-24) would never be kept."""
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    folder = tmp_path / "badrun"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"epochs": 1}))
    (folder / "checkpoint.pt").write_bytes(b"\x80\x04garbage")
    args = {"flag": ["--no-such-flag"], "init_from": ["--init-from", str(bad)],
            "resume": ["--resume", str(folder)], "resume_dir": ["--resume", str(tmp_path / "none")],
            "teacher": ["--task", "pro", "--kt", "actor", "--teacher", str(bad)],
            "dr_tune": ["--preset", "dr-tune"], "keep": ["--keep-epochs", "61,7b"],
            "keep_late": ["--epochs", "25", "--keep-epochs", "10,25"]}[kind]
    try:
        code = train.main(["--run-dir", str(tmp_path), *args])
    except SystemExit as e:  # argparse's own errors exit from inside parse_args
        code = e.code
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: error:"), lines
    assert kind != "keep_late" or "--keep-epochs 25 is past the last epoch, 24" in lines[0]
    assert not any(p.name.startswith("dr-tune") for p in tmp_path.iterdir())  # no run was started
    assert kind != "keep_late" or {p.name for p in tmp_path.iterdir()} == {"bad.pt", "badrun"}


@pytest.mark.slow
def test_train_presets_listed_and_quick_shrinks():
    cfg = train.parse_config(["--preset", "fig2-v", "--quick"])
    assert cfg.reward == "dis" and cfg.future_p == 0.0 and cfg.epochs == train.QUICK["epochs"]
    assert train.parse_config(["--preset", "fig2-vi"]).reward == "sparse"
    assert train.parse_config(["--preset", "fig2-vi"]).future_p == 0.0
    assert train.parse_config(["--preset", "fig2-ii"]).future_p == 0.8
    cfg = train.parse_config(["--preset", "pro-scratch", "--epochs", "7"])
    assert (cfg.task, cfg.kt, cfg.epochs) == ("pro", "scratch", 7)
    assert train.Config().workers == os.cpu_count()
    r = subprocess.run([sys.executable, str(_TRAIN_ROOT / "train.py"), "--help"], capture_output=True,
                       text=True, cwd=_TRAIN_ROOT, check=False)
    assert r.returncode == 0
    for name in train.PRESETS:
        assert name in r.stdout


@pytest.mark.slow
def test_train_real_envs_position_then_pro_collect(tmp_path):
    small = ["--workers", "1", "--epochs", "1", "--cycles", "1", "--rollouts", "1", "--batches", "2",
             "--test-rollouts", "1", "--batch-size", "32", "--buffer-size", "10000", "--agents", "0"]
    r = _train_run(tmp_path, *small, "--name", "pos", timeout=300)
    assert r.returncode == 0, r.stderr
    ck = _train_load(tmp_path / "pos" / "checkpoint.pt")
    assert ck["task"] == "position" and ck["dims"] == {"obs": 41, "goal": 3, "action": 9}
    assert abs(ck["max_action"] - 0.397) < 1e-6
    row = _train_progress(tmp_path / "pos")[0]
    assert int(row["env_steps"]) == 2 * 90
    assert float(row["test_score"]) < 0  # rrc_score sums are negative costs
    # xy columns: the xy distance never exceeds the 3-D one, and 3-D success (2 cm) implies xy success
    assert 0.0 <= float(row["xy_error"]) <= float(row["pos_error"])
    assert float(row["xy_success"]) in (0.0, 1.0)
    assert float(row["success_rate"]) <= float(row["xy_success"])
    # the position checkpoint teaches a Pro student (kt.py COLLECT: the teacher drives episodes)
    r = _train_run(tmp_path, "--preset", "pro-collect", "--teacher", str(tmp_path / "pos" / "best.pt"),
                   *small, "--name", "pro", timeout=300)
    assert r.returncode == 0, r.stderr
    ck = _train_load(tmp_path / "pro" / "checkpoint.pt")
    assert ck["task"] == "pro" and ck["dims"]["goal"] == 7
    row = _train_progress(tmp_path / "pro")[0]
    for k in ("pos_success", "ori_success", "success", "pos_error", "ori_error", "teacher_share"):
        assert k in row and np.isfinite(float(row[k])), k
    assert float(row["success"]) <= min(float(row["pos_success"]), float(row["ori_success"]))
    assert 0.0 <= float(row["ori_error"]) <= np.pi
    assert float(row["teacher_share"]) in (0.0, 1.0)  # one exploration episode
    # README deviations table: KT runs start with noise_eps 0.3 / random_eps 0.4 at epoch 0
    assert (float(row["noise_eps"]), float(row["random_eps"])) == (0.3, 0.4)
    # a Pro checkpoint cannot be a teacher (kt.py refuses it): exit 2 with one sentence
    r = _train_run(tmp_path, "--preset", "pro-actor", "--teacher", str(tmp_path / "pro" / "best.pt"),
                   timeout=300)
    assert r.returncode == 2 and "was trained on 'pro', not on 'position'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_train_kt_quick_presets_default_to_the_shipped_teacher():
    # the shipped policy is the teacher of every KT quick preset; a full-scale run must name one
    assert train.SHIPPED_TEACHER.is_file()
    for mode in ("actor-critic", "actor", "collect"):
        cfg = train.parse_config(["--preset", f"pro-{mode}", "--quick"])
        assert cfg.teacher == str(train.SHIPPED_TEACHER) and cfg.kt == mode and cfg.task == "pro"
    assert train.parse_config(["--preset", "pro-scratch", "--quick"]).teacher is None
    with pytest.raises(train.UsageError, match="needs --teacher"):
        train.parse_config(["--preset", "pro-actor"])


def test_train_progress_csv_gains_columns_on_resume(tmp_path):
    """A run resumed by a train.py that logs more columns rewrites progress.csv once with the union."""
    path = tmp_path / "progress.csv"
    train.write_progress(path, {"epoch": 0, "env_steps": 10, "success_rate": 0.0})
    train.write_progress(path, {"epoch": 1, "env_steps": 20, "success_rate": 0.5})
    train.write_progress(path, {"epoch": 2, "env_steps": 30, "success_rate": 1.0, "xy_error": 0.01})
    train.write_progress(path, {"epoch": 3, "env_steps": 40, "success_rate": 1.0})  # a column missing
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == ["epoch", "env_steps", "success_rate", "xy_error"]
    assert [r["epoch"] for r in rows] == ["0", "1", "2", "3"]
    assert [r["xy_error"] for r in rows] == ["", "", "0.01", ""]
    assert [r["success_rate"] for r in rows] == ["0.0", "0.5", "1.0", "1.0"]


# ================================================================================================
# evaluate.py: RRC 2021 evaluation, tables, figures (issue 5)
# ================================================================================================
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from trifinger_simulation import TriFingerPlatform
    from trifinger_simulation.tasks import move_cube
    from trifinger_simulation.tasks import move_cube_on_trajectory as mcot

_EVAL_ROOT = Path(evaluate.__file__).resolve().parent


def _evaluate_official_score(trajectory, actions):
    """Oracle: the official TriFingerPlatform (camera_delay_steps=0, as RRC 2021) driven by the same
    torques, one zero-torque step at reset (t = 0, not scored, as the reference env), then
    score = -sum over every 1 kHz step t of move_cube_on_trajectory.evaluate_state(trajectory, t,
    camera pose at t)."""
    platform = TriFingerPlatform(initial_object_pose=move_cube.Pose(position=mcot.INITIAL_CUBE_POSITION),
                                 camera_delay_steps=0)
    platform.append_desired_action(platform.Action(torque=np.zeros(9, dtype=np.float32)))
    traj = [(t, np.asarray(g).tolist()) for t, g in trajectory]
    score = 0.0
    for a in actions:
        for _ in range(50):
            t = platform.append_desired_action(platform.Action(torque=a))
            pose = platform.get_camera_observation(t).filtered_object_pose.position
            score -= mcot.evaluate_state(traj, t, pose)
    del platform
    return score


def _evaluate_scripted_policy(actions):
    it = iter(actions)
    return lambda obs: next(it)


def test_evaluate_score_of_scripted_episode_equals_official_evaluate_state():
    rng = np.random.default_rng(3)
    n = 160  # agent steps = 8000 simulator steps, 80 camera frames, two goal switches
    actions = rng.uniform(-0.397, 0.397, (n, 9)).astype(np.float32)
    goals = [env.sample_goal("position", rng) for _ in range(3)]
    trajectory = [(0, goals[0]), (3000, goals[1]), (5000, goals[2])]
    res = evaluate.run_episode(_evaluate_scripted_policy(actions), trajectory, "position", agent_steps=n,
                               env_kwargs={"reset_mode": "exact"})
    oracle = _evaluate_official_score(trajectory, actions)
    assert res["steps"] == n
    assert res["score"] == pytest.approx(oracle, rel=1e-9, abs=1e-9)
    # the cube was actually moved, so the check is not only of a resting cube
    res0 = evaluate.run_episode(lambda obs: np.zeros(9, np.float32), trajectory, "position", agent_steps=n)
    assert abs(res0["score"] - res["score"]) > 1e-3


def test_evaluate_pure_cost_on_full_schedule_equals_official():
    rng = np.random.default_rng(0)
    traj = env.sample_rrc_trajectory("position", rng)
    n = mcot.EPISODE_LENGTH
    t = np.arange(n)
    # sample-and-hold poses at 10 fps, a random walk inside the arena
    frames = np.cumsum(rng.normal(0, 0.003, (n // 100, 3)), axis=0) + [0, 0, 0.05]
    poses = np.repeat(frames, 100, axis=0)
    active = np.searchsorted([ti for ti, _ in traj], t, side="right") - 1  # the last goal with t_i <= t
    ours = env.rrc_position_cost(np.array([g for _, g in traj])[active], poses).sum()
    official_traj = [(ti, g.tolist()) for ti, g in traj]
    official = sum(mcot.evaluate_state(official_traj, int(ti), poses[ti]) for ti in range(n))
    assert ours == pytest.approx(official, rel=1e-12)
    idx = rng.integers(0, n, 500)  # and the active goal is the official one
    assert np.array_equal(np.array([mcot.get_active_goal(official_traj, int(i)) for i in idx]),
                          np.array([g for _, g in traj])[active[idx]])


def test_evaluate_goal_schedule_changes_exactly_at_rrc_times():
    traj = env.rrc_trajectories("position", 1, 11)[0]
    assert [t for t, _ in traj] == [0] + list(range(30000, 120000, 10000))
    official_traj = [(ti, g.tolist()) for ti, g in traj]
    t = np.arange(mcot.EPISODE_LENGTH + 1)
    idx = np.searchsorted([ti for ti, _ in traj], t, side="right") - 1
    changes = t[1:][np.diff(idx) != 0]
    assert changes.tolist() == list(range(30000, 120000, 10000))
    for b in changes:
        for tt in (b - 1, b, b + 1):
            assert np.array_equal(traj[idx[tt]][1], official_traj[idx[tt]][1])
            assert official_traj[idx[tt]][1] == mcot.get_active_goal(official_traj, int(tt))
    # in the env: the goal the policy sees switches at agent step 600 (t = 30000), not before
    seen, progress = [], []
    evaluate.run_episode(lambda obs: seen.append(obs["desired_goal"].copy()) or np.zeros(9, np.float32),
                         traj, "position", agent_steps=602, on_steps=progress.append)
    assert progress == [1] * 602  # the bar moves after every agent step
    seen = np.array(seen)  # seen[k] = goal for the action at t = 50 k
    assert np.all(seen[:600] == traj[0][1]) and np.all(seen[600:] == traj[1][1])


@pytest.mark.slow
def test_evaluate_same_seed_same_trajectories():
    a = env.rrc_trajectories("pro", 3, 5)
    b = env.rrc_trajectories("pro", 4, 5)
    c = env.rrc_trajectories("pro", 3, 6)
    for x, y in zip(a, b):
        assert all(tx == ty and np.array_equal(gx, gy) for (tx, gx), (ty, gy) in zip(x, y))
    assert not np.array_equal(a[0][0][1], c[0][0][1])
    assert not np.array_equal(a[0][0][1], a[1][0][1])
    assert all(g.shape == (7,) and abs(np.linalg.norm(g[3:]) - 1) < 1e-9 for _, g in a[0])
    # two parallel evaluations of the same baseline: identical trajectories and scores
    s = evaluate.EvalSettings(episodes=2, seed=4, agent_steps=12, workers=2)
    r1 = evaluate.evaluate(("random",), "position", s, progress=False)
    r2 = evaluate.evaluate(("random",), "position", s, progress=False)
    assert [r["score"] for r in r1] == [r["score"] for r in r2]
    assert [r["trajectory"] for r in r1] == [r["trajectory"] for r in r2]
    assert r1[0]["trajectory"] != r1[1]["trajectory"]


def _evaluate_hold_fingers(obs):
    """PD torques that hold the fingers at their start joints (they then never touch the cube)."""
    q, dq = obs["observation"][:9], obs["observation"][9:18]
    return np.clip(3.0 * (env.Q_INIT - q) - 0.1 * dq, -env.ACTION_MAX, env.ACTION_MAX)


@pytest.mark.parametrize("start", evaluate.TRAIN_STARTS)
def test_evaluate_train_protocol_errors_and_standard_errors_by_hand(tmp_path, start):
    """--protocol train. (1) Fingers held still, the cube stays where it starts, so an episode's
    errors follow from its start and its 3 goals, written out from an env reset with the same
    seed. (2) The CLI's summary is the mean and SD / sqrt(n) of its episodes, with the seeds
    (seed, i) of (1)."""
    for seed in (11, 12):
        ep = evaluate.run_train_episode(_evaluate_hold_fingers, "position", seed=seed, physics="fast",
                                        start=start)
        e = env.make("position", physics="fast", noisy_reset=start == "train")
        e.reset(seed=seed)
        p0 = np.array(e.unwrapped.initial_cube_pose[0])
        if start == "rrc":
            assert np.array_equal(p0, [0.0, 0.0, env.CUBE_WIDTH / 2])
        goals = np.array([e.unwrapped.trajectory[k // 30][1] for k in range(90)])  # goal of each action
        d = goals - p0
        assert ep["xy_error"] == pytest.approx(np.linalg.norm(d[:, :2], axis=1).mean(), abs=1e-4)
        assert ep["pos_error"] == pytest.approx(np.linalg.norm(d, axis=1).mean(), abs=1e-3)  # z settles
        assert ep["success"] == float(np.linalg.norm(d[-1]) <= 0.02) and ep["steps"] == 90
        assert ep["lifted_any"] == ep["lifted_last"] == ep["airborne_any"] == ep["airborne_last"] == 0.0
        assert ep["start"] == [*p0, *e.unwrapped.initial_cube_pose[1]]  # what --paired compares
        goals_of = [(t, list(g)) for t, g in e.unwrapped.trajectory]
        assert [(t, list(g)) for t, g in ep["trajectory"]] == goals_of
    out = tmp_path / "train.json"
    args = ["--policy", "zero", "--protocol", "train", "--start", start, "--episodes", "3", "--seed", "2",
            "--workers", "1", "--physics", "fast", "--json", str(out)]
    assert evaluate.main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["protocol"] == "train" and doc["start"] == start and len(doc["episodes"]) == 3
    zero = [evaluate.run_train_episode(lambda o: np.zeros(9, np.float32), "position", physics="fast",
                                       seed=int(np.random.SeedSequence([2, i]).generate_state(1)[0]),
                                       start=start) for i in range(3)]
    for written, direct in zip(doc["episodes"], zero):  # the goals written as JSON lists
        assert written.pop("trajectory") == [[t, list(g)] for t, g in direct.pop("trajectory")]
    assert doc["episodes"] == zero
    for k in evaluate.TRAIN_KEYS:
        x = np.array([ep[k] for ep in zero])
        assert doc[k]["mean"] == pytest.approx(x.mean())
        assert doc[k]["se"] == pytest.approx(x.std(ddof=1) / 3**0.5)
    assert evaluate.main(args[:-2] + ["--stuck"]) == 2  # RRC-only options are refused


def test_evaluate_pro_screen_measures_of_hand_made_steps():
    """train_measures on a hand-made 3-step Pro episode: orientation errors 0.1, 0.2, 0.3 rad give
    the mean 0.2 rad = 11.459 deg (tilts 0, 0.05, 0.1 rad: tilt 0.05, yaw 0.15 rad); the last step
    decides pos / ori / pose success and xy success;
    the score is the sum of the steps' rrc_score. The position task reports no orientation."""
    base = {"xy_error": 0.01, "pos_error": 0.02, "lifted": 1.0, "airborne": 0.0, "rrc_score": -2.0}
    infos = [{**base, "ori_error": 0.1, "tilt_error": 0.0, "is_success": 1.0, "pos_success": 1.0,
              "ori_success": 1.0, "xy_success": 1.0},
             {**base, "ori_error": 0.2, "tilt_error": 0.05, "is_success": 1.0, "pos_success": 1.0,
              "ori_success": 1.0, "xy_success": 1.0},
             {**base, "ori_error": 0.3, "tilt_error": 0.1, "is_success": 0.0, "pos_success": 0.0,
              "ori_success": 1.0, "xy_success": 1.0, "lifted": 0.0}]
    m = evaluate.train_measures(infos, "pro")
    assert m["ori_error_deg"] == pytest.approx(0.2 * 180 / math.pi)
    # tilt: mean of 0, 0.05, 0.1 rad = 0.05 rad; yaw: the rest, 0.15 rad
    assert m["tilt_error_deg"] == pytest.approx(0.05 * 180 / math.pi)
    assert m["yaw_error_deg"] == pytest.approx(0.15 * 180 / math.pi)
    assert (m["success"], m["pos_success"], m["ori_success"], m["xy_success"]) == (0.0, 0.0, 1.0, 1.0)
    assert (m["lifted_any"], m["lifted_last"], m["score"], m["steps"]) == (1.0, 0.0, -6.0, 3)
    position = evaluate.train_measures(infos, "position")
    assert not {"ori_error_deg", "tilt_error_deg", "ori_success", "pos_success"} & set(position)


def test_evaluate_pro_screen_orientation_of_a_cube_left_alone():
    """--protocol train --task pro with the fingers held still: the cube keeps its start pose, so the
    orientation error of each step is the angle between its goal's quaternion and the start
    quaternion (scipy's Rotation, written out here), its tilt the angle between the two frames' up
    directions, and the successes follow from the last goal."""
    for seed in (3, 4):
        ep = evaluate.run_train_episode(_evaluate_hold_fingers, "pro", seed=seed, physics="fast")
        e = env.make("pro", physics="fast")
        e.reset(seed=seed)
        p0, q0 = (np.array(x) for x in e.unwrapped.initial_cube_pose)
        goals = np.array([e.unwrapped.trajectory[k // 30][1] for k in range(90)])
        angles = [_env_angle(g[3:], q0) for g in goals]
        assert ep["ori_error_deg"] == pytest.approx(np.degrees(np.mean(angles)), abs=0.05)
        tilts = _env_tilt_oracle(goals[:, 3:], q0)
        assert ep["tilt_error_deg"] == pytest.approx(np.degrees(np.mean(tilts)), abs=0.05)
        assert ep["yaw_error_deg"] == pytest.approx(np.degrees(np.mean(angles) - np.mean(tilts)), abs=0.1)
        ori_ok, pos_ok = angles[-1] <= 0.384, np.linalg.norm(goals[-1, :3] - p0) <= 0.02
        assert (ep["ori_success"], ep["pos_success"], ep["success"]) == (ori_ok, pos_ok, ori_ok and pos_ok)


def test_evaluate_paired_pro_screen_orientation_lower_is_better(tmp_path, capsys):
    """--paired pairs the Pro screen's measures: ori_error_deg A 100, 120, 110 / B 90, 130, 100 gives
    d = -10, +10, -10 (mean -3.3333, SE 6.6667; lower is better: B better on 2, worse on 1);
    ori_success A 0, 0, 1 / B 1, 0, 1 gives +0.3333 +- 0.3333 (better on 1)."""
    def doc(ori, ok):
        eps = [{"ori_error_deg": a, "ori_success": b, "start": [0.01 * i, 0, 0.0325, 0, 0, 0, 1]}
               for i, (a, b) in enumerate(zip(ori, ok))]
        return {"policy": "p", "task": "pro", "protocol": "train", "start": "train", "seed": 0,
                "physics": "official", "episodes": eps}
    (tmp_path / "a.json").write_text(json.dumps(doc([100, 120, 110], [0, 0, 1])))
    (tmp_path / "b.json").write_text(json.dumps(doc([90, 130, 100], [1, 0, 1])))
    assert evaluate.main(["--paired", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[3:]}
    assert set(rows) == {"ori_error_deg", "ori_success"}
    assert rows["ori_error_deg"].split()[1:4] == ["-3.3333", "+-", "6.6667"]
    assert "B better on 2 of 3, worse on 1)" in rows["ori_error_deg"]
    assert rows["ori_success"].split()[1:4] == ["+0.3333", "+-", "0.3333"]
    assert "B better on 1 of 3, worse on 0)" in rows["ori_success"]


def test_evaluate_goal_segments_reached_and_drops_hand_counted():
    """GoalSegments on a hand-made 6-step episode: goal A (high) for 3 steps, then goal B (on the
    floor) for 3. A ends 1 cm off (reached, radius 2 cm), B ends 3 cm off (not reached). The cube is
    airborne at steps 1-2 and comes down at step 3 while A (high) is active: one drop; it is airborne
    again at step 4 and comes down at step 5 under B (a set-down on a floor goal): no drop."""
    a, b = np.array([0.0, 0.0, 0.08]), np.array([0.05, 0.0, 0.0325])
    goals = [a, a, a, b, b, b]  # the goal each action was chosen for
    nxt = goals[1:] + [b]  # the goal the observation after the step shows
    achieved = [a, a, a + [0.01, 0, 0], b, b, b + [0.03, 0, 0]]
    airborne = [1, 1, 0, 1, 0, 0]
    seg = evaluate.GoalSegments(0.02)
    for t in range(6):
        seg.step(goals[t], {"desired_goal": nxt[t], "achieved_goal": achieved[t]},
                 {"airborne": float(airborne[t])}, last=t == 5)
    assert seg.counts == {"segments": 2, "segments_reached": 1, "drops": 1}
    # Pro goals: A ends 1 cm off and rotated 20 deg about z from A's orientation (within 22 deg),
    # B ends 3 cm off and rotated 30 deg: reached 1, oriented 1, both 1
    qa, q20 = np.array([0.0, 0, 0, 1]), Rotation.from_euler("z", 20, degrees=True).as_quat()
    q30 = Rotation.from_euler("z", 30, degrees=True).as_quat()
    goals7 = [np.r_[g, qa] for g in goals]
    nxt7 = goals7[1:] + [goals7[-1]]
    quats = [qa, qa, q20, qa, qa, q30]
    seg = evaluate.GoalSegments(0.02, 0.384, step_size=50)
    # per-step info sums (over an agent step's 50 simulator steps): rrc_score -1..-6, rrc2020 -10..-60,
    # pos_dev 1..6 m, ori_dev 0.1..0.6 rad; segment A sums steps 0-2, B steps 3-5
    for t in range(6):
        info = {"airborne": float(airborne[t]), "rrc_score": -(t + 1.0), "rrc2020_score": -10.0 * (t + 1),
                "pos_dev": t + 1.0, "ori_dev": 0.1 * (t + 1), "tilt_dev": 0.05 * (t + 1)}
        seg.step(goals7[t], {"desired_goal": nxt7[t], "achieved_goal": np.r_[achieved[t], quats[t]]},
                 info, last=t == 5)
    assert seg.counts == {"segments": 2, "segments_reached": 1, "drops": 1, "segments_oriented": 1,
                          "segments_posed": 1}
    (sa, sb) = seg.by_segment
    assert sa["sim_steps"] == sb["sim_steps"] == 150 and (sa["goal_z"], sb["goal_z"]) == (0.08, 0.0325)
    assert (sa["reached"], sa["oriented"], sb["reached"], sb["oriented"]) == (1, 1, 0, 0)
    assert (sa["score"], sb["score"]) == (-6.0, -15.0)
    assert (sa["rrc2020_score"], sb["rrc2020_score"]) == (-60, -150)
    assert sa["pos_dev_m"] == pytest.approx(6 / 150) and sb["pos_dev_m"] == pytest.approx(15 / 150)
    assert sa["ori_dev_deg"] == pytest.approx(math.degrees(0.6 / 150))
    assert sb["ori_dev_deg"] == pytest.approx(math.degrees(1.5 / 150))
    # tilt_dev 0.05..0.3 rad: A sums 0.3, B 0.75; the yaw part is the rest (0.3 and 0.75 rad)
    assert sa["tilt_dev_deg"] == pytest.approx(math.degrees(0.3 / 150))
    assert sb["yaw_dev_deg"] == pytest.approx(math.degrees((1.5 - 0.75) / 150))
    # the episode's sums (run_episode's score and Table 4 means): steps 0-5 by hand
    assert seg.totals == pytest.approx({"rrc_score": -21.0, "rrc2020_score": -210.0, "pos_dev": 21.0,
                                        "ori_dev": 2.1, "tilt_dev": 1.05})


def test_evaluate_segments_by_hand(tmp_path, capsys):
    """--segments on hand-made Pro files of 2 episodes x 2 goal segments (1,000 simulator steps each).
    Orientation points = -dev_angle / 360 * steps (-angle/(2 pi) per step): A's dev_angle 90, 180 /
    90, 36 deg gives -250, -500 / -250, -100; position points = rrc2020_score minus them: A's rrc2020
    -300, -600 / -400, -100 gives -50, -100 / -150, 0. B's dev_angle 72, 180 / 36, 36 (orientation
    points -200, -500 / -100, -100) with the same rrc2020: B minus A at segment 0 = +50, +150 (mean
    +100, SE 50), segment 1 = 0, 0; position points B minus A at segment 0 = -50, -150. A file without
    segment records and three files are refused in one sentence, exit 2."""
    def doc(angles, rrc2020, reached):
        eps = [{"trajectory": [[0, [0, 0, 0.05]], [1000, [0, 0, 0.07]]], "by_segment": [
            {"sim_steps": 1000, "goal_z": z, "score": -1.0, "reached": r, "oriented": 0, "rrc2020_score": s,
             "pos_dev_m": 0.01, "ori_dev_deg": a} for z, a, s, r in zip((0.05, 0.07), ang, rrc, rea)]}
            for ang, rrc, rea in zip(angles, rrc2020, reached)]
        return {"policy": "p", "task": "pro", "seed": 0, "physics": "official", "episodes": eps}
    a = doc([[90, 180], [90, 36]], [[-300, -600], [-400, -100]], [[1, 0], [1, 1]])
    b = doc([[72, 180], [36, 36]], [[-300, -600], [-400, -100]], [[0, 0], [1, 1]])
    old = {**a, "episodes": [{k: v for k, v in e.items() if k != "by_segment"} for e in a["episodes"]]}
    for name, d in (("a.json", a), ("b.json", b), ("old.json", old)):
        (tmp_path / name).write_text(json.dumps(d))
    assert evaluate.main(["--segments", str(tmp_path / "a.json")]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert rows[1] == ["seg", "t_start", "goal", "z", "(cm)", "dev_dis", "dev_angle", "reached", "oriented",
                       "pos_points", "ori_points"]
    assert rows[2] == ["0", "0", "5.0", "0.0100", "90.0", "2", "0", "-100", "-250"]
    assert rows[3] == ["1", "1,000", "7.0", "0.0100", "108.0", "1", "0", "-50", "-300"]
    assert rows[4] == ["all", "-150", "-550"]  # the episode sums' means
    assert evaluate.main(["--segments", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert rows[9][0] == "0" and rows[9][4:7] == ["-36.0", "+-", "18.0"]  # dev_angle: -18, -54
    assert rows[9][7:10] == ["-0.50", "+-", "0.50"]  # reached: -1, 0
    assert rows[9][13:19] == ["-100", "+-", "50", "100", "+-", "50"]  # pos_points, ori_points
    assert rows[10][13:19] == ["0", "+-", "0", "0", "+-", "0"]
    assert rows[11] == ["all", "-100", "+-", "50", "100", "+-", "50"]
    for args, word in (([str(tmp_path / "old.json")], "segment records"),
                       ([str(tmp_path / "a.json")] * 3, "one file")):
        assert evaluate.main(["--segments", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0] and err[0].endswith(".")


def test_evaluate_segments_tilt_columns_by_hand(tmp_path, capsys):
    """--segments on a Pro file with the tilt split (2 episodes x 2 segments of 1,000 simulator steps):
    tilt 36, 72 / 36, 0 deg gives dev_tilt 36, 36 and tilt points -tilt / 360 * steps = -100, -200 /
    -100, 0 (means -100, -100; the episode sums' mean -200; dev_angle 90 deg everywhere: orientation
    points -250 a segment, position points -400 + 250 = -150). Paired with a file written before the
    split, the common columns are compared and the tilt ones left out."""
    def doc(tilts):
        eps = [{"trajectory": [[0, [0, 0, 0.05]], [1000, [0, 0, 0.07]]], "by_segment": [
            {"sim_steps": 1000, "goal_z": z, "score": -1.0, "reached": 0, "oriented": 0,
             "rrc2020_score": -400, "pos_dev_m": 0.01, "ori_dev_deg": 90.0,
             **({"tilt_dev_deg": t, "yaw_dev_deg": 90.0 - t} if t is not None else {})}
            for z, t in zip((0.05, 0.07), ep)]} for ep in tilts]
        return {"policy": "p", "task": "pro", "seed": 0, "physics": "official", "episodes": eps}
    (tmp_path / "a.json").write_text(json.dumps(doc([[36, 72], [36, 0]])))
    (tmp_path / "old.json").write_text(json.dumps(doc([[None, None], [None, None]])))
    assert evaluate.main(["--segments", str(tmp_path / "a.json")]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert rows[1][-2:] == ["dev_tilt", "tilt_points"]
    assert rows[2][-2:] == ["36.0", "-100"] and rows[3][-2:] == ["36.0", "-100"]
    assert rows[4] == ["all", "-300", "-500", "-200"]  # pos, ori and tilt points: episode sums' means
    assert evaluate.main(["--segments", str(tmp_path / "old.json"), str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "dev_tilt" not in out.split("B minus A")[1] and "ori_points" in out.split("B minus A")[1]


def test_evaluate_paired_differences_by_hand(tmp_path, capsys):
    """--paired on two hand-made 4-episode train-protocol files: success A 1,0,0,1 / B 1,1,0,0 gives
    d = 0,+1,0,-1 (mean 0, sd sqrt(2/3), SE sqrt(2/3)/2 = 0.4082; better on 1, worse on 1); score
    A -10,-20,-30,-40 / B -8,-20,-26,-46 gives d = +2,0,+4,-6 (mean 0, sd sqrt(56/3), SE 2.1602);
    xy_error A 0.05 each / B 0.04,0.05,0.06,0.03 gives d = -0.01,0,+0.01,-0.02 (lower is better:
    better on 2, worse on 1). Both sides are named (path, sha256, epoch, env steps where recorded). A
    file of another seed, one whose cube starts differ, a missing file, a file with no episodes and
    two 1-episode files (no SE) are refused in one sentence, exit 2."""
    def doc(success, score, xy_error, seed=0):
        eps = [{"success": a, "score": b, "xy_error": c, "start": [0.01 * i, 0, 0.0325, 0, 0, 0, 1]}
               for i, (a, b, c) in enumerate(zip(success, score, xy_error))]
        return {"policy": "p", "task": "position", "protocol": "train", "start": "train", "seed": seed,
                "physics": "official", "episodes": eps}
    a = doc([1, 0, 0, 1], [-10, -20, -30, -40], [0.05] * 4)
    a["policy_id"] = {"path": "runs/x/checkpoint.pt", "sha256": "0123456789abcdef" * 4, "task": "position",
                      "epoch": 7, "env_steps": 79200}
    b = doc([1, 1, 0, 0], [-8, -20, -26, -46], [0.04, 0.05, 0.06, 0.03])
    moved = json.loads(json.dumps(b))
    moved["episodes"][2]["start"][0] += 1e-9
    one = {**a, "episodes": a["episodes"][:1]}
    one_b = {**b, "episodes": b["episodes"][:1]}
    for name, d in (("a.json", a), ("b.json", b), ("other.json", {**b, "seed": 1}), ("empty.json", {}),
                    ("moved.json", moved), ("one.json", one), ("one-b.json", one_b)):
        (tmp_path / name).write_text(json.dumps(d))
    assert evaluate.main(["--paired", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out.splitlines()
    named = "runs/x/checkpoint.pt (sha256 0123456789abcdef, epoch 7, 79,200 env steps)"
    assert out[0] == f"A {tmp_path / 'a.json'}: {named}"
    assert out[1] == f"B {tmp_path / 'b.json'}: p (no sha256 recorded)"
    rows = {line.split()[0]: line.split() for line in out[3:]}
    assert set(rows) == {"success", "score", "xy_error"}  # only the measures both files hold
    assert rows["success"][1:4] == ["+0.0000", "+-", f"{math.sqrt(2 / 3) / 2:.4f}"]
    assert rows["score"][1:4] == ["+0.0000", "+-", f"{math.sqrt(56 / 3) / 2:.4f}"]
    assert rows["xy_error"][1] == "-0.0050" and "better on 2 of 4, worse on 1)" in " ".join(rows["xy_error"])
    assert "better on 1 of 4, worse on 1)" in " ".join(rows["success"])
    for bad, word in (("other.json", "seed"), ("moved.json", "cube starts"), ("missing.json", "missing.json"),
                      ("empty.json", "empty.json")):
        assert evaluate.main(["--paired", str(tmp_path / "a.json"), str(tmp_path / bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0] and err[0].endswith(".")
    assert evaluate.main(["--paired", str(tmp_path / "one.json"), str(tmp_path / "one-b.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at least 2" in err[0] and err[0].endswith(".")


def test_evaluate_paired_pools_comma_joined_files_of_two_seeds(tmp_path, capsys):
    """--paired A0,A1 B0,B1 pairs A0 with B0 and A1 with B1 and pools the episodes: success
    A0 1,0 / B0 1,1 and A1 0,0 / B1 1,0 give d = 0,+1,+1,0 (mean 0.5, sd sqrt(1/3), SE
    sqrt(1/3)/2 = 0.2887; better on 2 of 4), over the seeds 0, 1. A side with more files than the
    other, and a side pooling two policies' files, are refused in one sentence, exit 2."""
    def doc(success, seed, sha="ab" * 32):
        eps = [{"success": a, "start": [0.01 * i + seed, 0, 0.0325, 0, 0, 0, 1]}
               for i, a in enumerate(success)]
        return {"policy": "p", "task": "position", "protocol": "train", "start": "train", "seed": seed,
                "physics": "official", "episodes": eps,
                "policy_id": {"path": "x.pt", "sha256": sha, "epoch": 1, "env_steps": 10}}
    files = {"a0": doc([1, 0], 0), "a1": doc([0, 0], 1), "b0": doc([1, 1], 0, "cd" * 32),
             "b1": doc([1, 0], 1, "cd" * 32), "c1": doc([0, 0], 1, "ef" * 32)}
    for name, d in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(d))
    f = {name: str(tmp_path / f"{name}.json") for name in files}
    assert evaluate.main(["--paired", f"{f['a0']},{f['a1']}", f"{f['b0']},{f['b1']}"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "paired over the same 4 episodes" in out[2] and "seeds 0, 1" in out[2]
    row = [line.split() for line in out[3:] if line.split()[0] == "success"][0]
    assert row[1:4] == ["+0.5000", "+-", f"{math.sqrt(1 / 3) / 2:.4f}"]
    assert "better on 2 of 4, worse on 0)" in " ".join(row)
    for a_side, b_side, word in ((f"{f['a0']},{f['a1']}", f["b0"], "as many"),
                                 (f"{f['a0']},{f['c1']}", f"{f['b0']},{f['b1']}", "different policies")):
        assert evaluate.main(["--paired", a_side, b_side]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0] and err[0].endswith(".")


@pytest.mark.slow
def test_evaluate_reads_the_checkpoint_once_whatever_happens_to_the_file(tmp_path, monkeypatch):
    """An evaluation on 2 workers whose checkpoint file is replaced by another policy's once the first
    episode has started (every episode job overwrites it before it runs, so the third job, at the
    latest, would read the other policy) gives the same per-episode results as an undisturbed
    evaluation of the original, and its JSON names the original's sha256; negative control: the
    other policy's own evaluation differs on those episodes."""
    ckpt, other = tmp_path / "policy.pt", evaluate.ROOT / "pretrained" / "position-pusher.pt"
    ckpt_copy = tmp_path / "original.pt"
    shutil.copy(evaluate.PRETRAINED, ckpt)
    shutil.copy(evaluate.PRETRAINED, ckpt_copy)
    sha256 = hashlib.sha256(ckpt.read_bytes()).hexdigest()

    def run(path, name):
        out = tmp_path / name
        assert evaluate.main([str(path), "--protocol", "train", "--episodes", "3", "--seed", "3",
                              "--workers", "2", "--physics", "fast", "--json", str(out)]) == 0
        return json.loads(out.read_text())

    undisturbed, of_other = run(ckpt, "undisturbed.json"), run(other, "other.json")
    original_episode = evaluate.run_train_episode

    def replace_then_run(*args, **kwargs):  # runs in the forked episode worker
        shutil.copy(other, ckpt)
        return original_episode(*args, **kwargs)

    monkeypatch.setattr(evaluate, "run_train_episode", replace_then_run)
    disturbed = run(ckpt, "disturbed.json")
    assert hashlib.sha256(ckpt.read_bytes()).digest() != bytes.fromhex(sha256)  # it was replaced
    assert disturbed["episodes"] == undisturbed["episodes"]
    assert disturbed["policy_id"] == undisturbed["policy_id"]
    epoch = torch.load(ckpt_copy, weights_only=True)["epoch"]  # the shipped file's own field
    assert disturbed["policy_id"]["sha256"] == sha256 and disturbed["policy_id"]["epoch"] == epoch
    assert [e["xy_error"] for e in of_other["episodes"]] != [e["xy_error"] for e in undisturbed["episodes"]]


def test_evaluate_stuck_heuristic_takes_7_random_steps_after_50_fails():
    h = evaluate.StuckHeuristic()
    pattern = []
    for _ in range(130):
        pattern.append(h.take_random())
        h.update(0.05)  # always more than 4 cm off in xy
    first = pattern.index(True)
    assert first == 50 and pattern[50:57] == [True] * 7 and pattern[57] is False
    assert pattern[57:106] == [False] * 49 and pattern[106:113] == [True] * 7
    h = evaluate.StuckHeuristic()
    for _ in range(49):
        h.update(0.05)
    h.update(0.03)  # within 4 cm: the count restarts
    assert not h.take_random()


def test_evaluate_paper_numbers_agree_across_tables():
    """paper_data.json is copied by hand from the paper; the paper states several numbers twice, so a
    typo shows as a disagreement: each raw column's printed Avg is the mean of its 15 trajectories, the
    Avg rows are Table 3's simulation column and Table 4's entries (the paper rounds: 0.001 m, 0.5 deg),
    and Table 2's Sim column is Table 3's Scratch(NDR) simulation column, with its average their mean."""
    paper = evaluate.PAPER
    for column, values in paper["raw"].items():
        assert len(values) == 16, column
        rounding = 1e-4 if column.endswith(("-pos", "-ori")) else 0.6  # deviations 4 decimals, scores whole
        assert np.mean(values[:15]) == pytest.approx(values[15], abs=rounding), column
    for seed in map(str, evaluate.SEEDS):
        sim = [typ[0] for typ in paper["table3"][seed]]
        assert sim == pytest.approx([paper["raw"][f"{k}-{seed}"][15] for k in ("DR", "NDR", "Tune")], abs=1)
        assert paper["table2"][seed]["Sim"] == sim[1]
    for (pos, deg), k in zip(paper["table4"].values(), ("AC", "A", "C", "S", "T")):
        assert pos == pytest.approx(paper["raw"][k + "-pos"][15], abs=1e-3)
        assert deg == pytest.approx(math.degrees(paper["raw"][k + "-ori"][15]), abs=0.5)
    assert np.mean([paper["table2"][seed]["Sim"] for seed in map(str, evaluate.SEEDS)]) == pytest.approx(
        paper["table2"]["average"]["Sim"][0], abs=1)


def _evaluate_write_ckpt(path, task, epoch=0):
    agent = ddpg.DDPG(41, 3 if task == "position" else 7, 9, 0.397)
    ddpg.save_checkpoint(str(path), ddpg.build_checkpoint(agent, task=task, epoch=epoch))


def _evaluate_fake_run(runs, name, scores, epochs=3, task="position", extra=None, config=None, ckpt_epoch=0):
    folder = runs / name
    folder.mkdir(parents=True)
    ck = folder / "checkpoint.pt"
    _evaluate_write_ckpt(ck, task, ckpt_epoch)  # read, but not evaluated: the cache below names its sha256
    sha256 = hashlib.sha256(ck.read_bytes()).hexdigest()
    eps = [{"index": i, "score": s, **(extra or {})} for i, s in enumerate(scores)]
    (folder / f"eval-sim-{task}-seed0-n15-k2400.json").write_text(json.dumps({"policy_id": {"sha256": sha256},
                                                                               "episodes": eps}))
    (folder / "config.json").write_text(json.dumps({"epochs": epochs, **(config or {})}))
    with open(folder / "progress.csv", "w") as f:
        f.write("epoch,env_steps,wall_time,success_rate,test_score\n")
        f.writelines(f"{e},{(e + 1) * 1000},1.0,{0.1 * (e + 1)},-100\n" for e in range(epochs))


def _spy_on_plot(monkeypatch):
    """Record what evaluate._plot is handed ({'panels', 'per_row'}) while it still draws the PNG."""
    seen, real_plot = {}, evaluate._plot

    def spy(panels, path, per_row=3):
        seen.update(panels=panels, per_row=per_row)
        real_plot(panels, path, per_row)

    monkeypatch.setattr(evaluate, "_plot", spy)
    return seen


def test_evaluate_table_and_figure_on_fake_runs(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    _evaluate_fake_run(runs, "position-s0", [-5000.0, -6000.0], config={"agents": 8})
    _evaluate_fake_run(runs, "position-s123", [-7000.0], config={"agents": 8})
    t = evaluate.Tables(runs, progress=False)
    out = evaluate.table2(t).splitlines()
    assert out[0].startswith("Table 2") and out[1].split()[0] == "Seed"
    rows = {line.split()[0]: line.split()[1:] for line in out[2:5]}  # Robch1 5 6, Sim, Avg (paper), ours
    assert rows["0"] == ["-12,175", "-11,300", "-9,913", "-5,447", "-11,129", "-5,500"]
    assert rows["123"][3:] == ["-6,376", "-9,417", "-7,000"]
    assert rows["200"][3] == "-7,277" and rows["200"][-1] == "-"  # seed 200 missing
    average = next(line for line in out if line.startswith("Average over seeds"))
    assert "-6,367 +- 920" in average and "Sim - (ours" in average  # no average without all seeds
    cmds = [line.strip() for line in out if line.strip().startswith("python train.py")]
    assert cmds == ["python train.py --preset position --seed 200 --run-dir " + str(runs)
                    + " --name position-s200"]
    # figure 2 from the fake progress.csv files (1,000-3,000 env steps in all, 8 agents), as its caption:
    # x per agent, and a trend line, here the mean of all 3 points (all within TREND_STEPS / 2)
    seen = _spy_on_plot(monkeypatch)
    t = evaluate.Tables(runs, progress=False)
    text = evaluate.figure(t, "2", tmp_path / "fig")
    assert (tmp_path / "fig" / "figure2.png").stat().st_size > 1000
    line = next(x for x in text.splitlines() if x.strip().startswith("(i)"))
    assert "final 0.300 at 375 per agent (trend 0.200)" in line, line
    x, y, n, tr = seen["panels"][0][3]["(i) HER on r_xy, r_z not relabelled (ours)"]
    assert list(x) == [125, 250, 375] and np.allclose(y, [0.1, 0.2, 0.3]) and n == 2
    assert np.allclose(tr, [0.2, 0.2, 0.2]) and seen["panels"][0][1] == "environment steps per agent"
    assert any("--preset fig2-vi --seed 0" in x for x in text.splitlines())


@pytest.mark.slow
def test_evaluate_bad_checkpoint_exits_2_with_one_sentence(tmp_path):
    r = subprocess.run([sys.executable, str(_EVAL_ROOT / "evaluate.py"), str(tmp_path / "missing.pt")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120, check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "missing.pt" in err[0] and err[0].endswith(".")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage")
    assert evaluate.main([str(junk)]) == 2
    pos = tmp_path / "position.pt"
    _evaluate_write_ckpt(pos, "position")
    with pytest.raises(ddpg.UsageError, match=r"trained on 'position', not on 'pro'"):
        evaluate.checkpoint_spec(pos, "pro")
    assert evaluate.main([str(pos), "--task", "pro"]) == 2
    pro = tmp_path / "pro.pt"
    _evaluate_write_ckpt(pro, "pro")
    assert evaluate.main([str(pro), "--task", "position"]) == 2
    # the same position checkpoint runs on its own task, and on Pro only as an xyz-only teacher
    assert evaluate.checkpoint_spec(pos)[0] == "position"
    assert evaluate.main([str(pos), "--task", "pro", "--position-goal-only", "--episodes", "1",
                          "--agent-steps", "3", "--workers", "1"]) == 0


def test_evaluate_no_argument_default_writes_a_video(tmp_path, capsys):
    gif = tmp_path / "clip.gif"
    assert evaluate.main(["--agent-steps", "6", "--video", str(gif), "--workers", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("No checkpoint given")
    assert ("evaluating the shipped policy" in out[0]) == evaluate.PRETRAINED.is_file()
    assert "1 trajectory" in out[1] and "TRUNCATED" in out[1]
    assert gif.stat().st_size > 1000
    assert evaluate.main(["--policy", "zero", "--video", str(tmp_path / "clip.avi")]) == 2


def test_evaluate_video_episode_records_that_episode(tmp_path, capsys):
    """--video-episode K renders episode K (its own trajectory and seed), not episode 1."""
    s = evaluate.EvalSettings(episodes=2, agent_steps=6, workers=1)
    results = evaluate.evaluate(("zero",), "position", s, render_steps=6, progress=False, render_episode=1)
    assert "frames" not in results[0] and len(results[1]["frames"]) > 0
    trajs = env.rrc_trajectories("position", 2, s.seed, None)
    alone = [evaluate._episode_job(i, ("zero",), "position", s, trajs[i], 6, on_steps=lambda k: None)
             for i in (0, 1)]
    assert all(np.array_equal(a, b) for a, b in zip(results[1]["frames"], alone[1]["frames"]))
    assert not np.array_equal(alone[0]["frames"][-1], alone[1]["frames"][-1])  # other goal on screen
    gif = tmp_path / "two.gif"
    argv = ["--policy", "zero", "--episodes", "2", "--agent-steps", "6", "--workers", "1",
            "--video", str(gif)]
    assert evaluate.main(argv + ["--video-episode", "2"]) == 0
    assert "of episode 2)" in capsys.readouterr().out and gif.stat().st_size > 1000
    assert evaluate.main(argv + ["--video-episode", "3"]) == 2
    assert "--video-episode 3: give 1 to --episodes (2)." in capsys.readouterr().err


def test_evaluate_table4_on_fake_runs(tmp_path):
    runs = tmp_path / "runs"
    teacher = runs / "my-teacher"
    _evaluate_fake_run(runs, "my-teacher", [-1.0], task="pro",
                       extra={"pos_dev_m": 0.0241, "ori_dev_deg": 126.0, "ori_dev_rad": 2.2,
                              "rrc2020_score": -9.0})
    for k, preset in enumerate(("pro-actor-critic", "pro-actor", "pro-collect", "pro-scratch")):
        _evaluate_fake_run(runs, f"{preset}-s123", [-1.0, -2.0], task="pro",
                           config={"teacher": str(teacher / "checkpoint.pt")},
                           extra={"pos_dev_m": 0.01 * (k + 1), "ori_dev_deg": 70.0 + k,
                                  "ori_dev_rad": 1.0 + k, "rrc2020_score": -100.0 * k},
                           ckpt_epoch=25 if preset == "pro-collect" else 0)
    out = evaluate.table4(evaluate.Tables(runs, progress=False)).splitlines()
    header = out[1].split()
    assert header == ["ACTOR-CRITIC", "ACTOR", "COLLECT", "SCRATCH", "TEACHER"]
    rows = {line[:40].strip(): line[40:].split() for line in out[2:8]}
    assert rows["position dev_dis (m), paper"] == ["0.023", "0.066", "0.031", "0.134", "0.024"]
    assert rows["position dev_dis (m), ours"] == ["0.010", "0.020", "0.030", "0.040", "0.024"]
    assert rows["orientation dev_angle (deg), paper"] == ["75.8", "98.6", "84.9", "142.2", "126.2"]
    assert rows["orientation dev_angle (deg), ours"] == ["70.0", "71.0", "72.0", "73.0", "126.0"]
    assert "my-teacher" in out[-1] and not any("python train.py" in x for x in out)
    assert rows["of it tilt (deg), ours"] == ["-"] * 5  # files written before the tilt split
    # ACTOR-CRITIC's kept epoch 25 (its RRC evaluation, eval-e25-official.json), COLLECT's budget (its
    # checkpoint is epoch 25, ACTOR-CRITIC's epoch 0): a sixth column, with the tilt split
    early = runs / "pro-actor-critic-s123" / "checkpoint-e25.pt"
    _evaluate_write_ckpt(early, "pro")
    sha256 = hashlib.sha256(early.read_bytes()).hexdigest()
    eps = [{"score": -1.0, "pos_dev_m": 0.0333, "ori_dev_deg": 99.5, "ori_dev_rad": 1.7,
            "rrc2020_score": -3.0, "tilt_dev_deg": 61.25}]
    (early.parent / "eval-e25-official.json").write_text(json.dumps({"policy_id": {"sha256": sha256},
                                                                     "episodes": eps}))
    out = evaluate.table4(evaluate.Tables(runs, progress=False)).splitlines()
    assert out[1].split() == ["ACTOR-CRITIC", "ACTOR", "COLLECT", "SCRATCH", "TEACHER", "AC", "e25"]
    rows = {line[:40].strip(): line[40:].split() for line in out[2:8]}
    assert rows["position dev_dis (m), paper"][-1] == "-"
    assert rows["position dev_dis (m), ours"][-1] == "0.033"
    assert rows["orientation dev_angle (deg), ours"] == ["70.0", "71.0", "72.0", "73.0", "126.0", "99.5"]
    assert rows["of it tilt (deg), ours"] == ["-"] * 5 + ["61.2"]
    raw = evaluate.table_raw(evaluate.Tables(runs, progress=False)).splitlines()
    first = next(line for line in raw if line.startswith("1 ") and "/" in line).split()
    assert first == ["1", "0.0201/1.3000", "0.0100/1.0000", "0.0698/1.7481", "0.0200/2.0000", "0.0248/1.5535",
                     "0.0300/3.0000", "0.1654/2.5957", "0.0400/4.0000", "0.0215/2.0159", "0.0241/2.2000"]
    assert any("--preset dr-scratch --seed 0" in x for x in raw)
    # a kept copy of checkpoint.pt's own epoch (0 here; its sitting's eval-e0-official.json) is the
    # file the run's column reads; checkpoint.pt's own cache is then left unread
    last = runs / "pro-actor-s123" / "checkpoint-e0.pt"
    _evaluate_write_ckpt(last, "pro")
    sha256 = hashlib.sha256(last.read_bytes()).hexdigest()
    doc = {"policy_id": {"sha256": sha256}, "episodes": [{**eps[0], "ori_dev_deg": 88.8}]}
    (last.parent / "eval-e0-official.json").write_text(json.dumps(doc))
    out = evaluate.table4(evaluate.Tables(runs, progress=False)).splitlines()
    rows = {line[:40].strip(): line[40:].split() for line in out[2:8]}
    assert rows["orientation dev_angle (deg), ours"] == ["70.0", "88.8", "72.0", "73.0", "126.0", "99.5"]


def test_evaluate_table4_teacher_column_is_computed_once_into_a_file_beside_it(tmp_path, monkeypatch):
    """The teacher, a file in pretrained/ outside the runs folder: the first --table 4 evaluates it
    and writes pretrained/eval-<stem>-sim-pro-seed0-n15-k2400.json (its sha256 inside); the second
    reads that file and evaluates nothing; a changed teacher file is evaluated again."""
    runs, pretrained = tmp_path / "runs", tmp_path / "pretrained"
    pretrained.mkdir()
    teacher = pretrained / "kt-teacher.pt"
    _evaluate_write_ckpt(teacher, "position")
    monkeypatch.setattr(evaluate, "PRETRAINED", pretrained / "position.pt")
    for preset in evaluate.TABLE4_METHODS.values():
        _evaluate_fake_run(runs, f"{preset}-s123", [-1.0], task="pro", config={"teacher": str(teacher)},
                           extra={"pos_dev_m": 0.01, "ori_dev_deg": 70.0, "rrc2020_score": -1.0})
    calls = []

    def fake_evaluate(spec, task, s, **kwargs):
        calls.append((spec[0], task, s.episodes, s.agent_steps))
        return [{"score": -5.0, "pos_dev_m": 0.0523, "ori_dev_deg": 121.5, "rrc2020_score": -2.0}]

    monkeypatch.setattr(evaluate, "evaluate", fake_evaluate)
    first = evaluate.table4(evaluate.Tables(runs, progress=False))
    cache = pretrained / "eval-kt-teacher-sim-pro-seed0-n15-k2400.json"
    assert calls == [("checkpoint", "pro", 15, evaluate.RRC_AGENT_STEPS)] and cache.is_file()
    sha256 = hashlib.sha256(teacher.read_bytes()).hexdigest()
    assert json.loads(cache.read_text())["policy_id"]["sha256"] == sha256
    assert evaluate.table4(evaluate.Tables(runs, progress=False)) == first and len(calls) == 1
    ours = next(line for line in first.splitlines() if line.startswith("orientation dev_angle (deg), ours"))
    assert ours.split()[-1] == "121.5"
    _evaluate_write_ckpt(teacher, "position")  # another teacher file (fresh random weights): evaluated anew
    evaluate.table4(evaluate.Tables(runs, progress=False))
    assert len(calls) == 2


def _evaluate_kt_progress(folder, pos, ori, xy, epochs=25):
    """A Pro run's progress.csv with linear reward curves pos / ori = (first, last) and xy success;
    its orientation error (radians, as train.py logs it) is 40 - r_ori degrees."""
    with open(folder / "progress.csv", "w") as f:
        f.write("epoch,env_steps,wall_time,success_rate,xy_success,reward_pos,reward_ori,reward_pose,ori_error\n")
        for e in range(epochs):
            p, o = (np.interp(e, [0, epochs - 1], v) for v in (pos, ori))
            f.write(f"{e},{(e + 1) * 9900},1.0,0.0,{xy},{p},{o},{p + o},{math.radians(40 - o)}\n")


def _evaluate_kt_claims(out):
    """The verdict words of --figure kt's five claims (the lines before its ACTOR-CRITIC vs COLLECT part)."""
    claims = out.split(" Orientation, ACTOR-CRITIC vs COLLECT")[0]
    return [line.split(maxsplit=1)[0] for line in claims.splitlines()
            if line.startswith(("  holds", "  does", "  within"))]


def test_evaluate_kt_figure_reward_panels_and_claim_verdicts(tmp_path, monkeypatch):
    """--figure kt draws reward_pos / reward_ori / reward_pose and the orientation error in degrees,
    and judges the paper's four claims on the first / last 10 epochs (orientation on the error in
    degrees): all hold on curves made to fit them; reordering two schemes makes
    exactly the claims that depend on them fail; two equal curves are 'within noise'; a missing
    run gives no verdicts."""
    runs = tmp_path / "runs"
    curves = {"pro-actor-critic": ((-40, -20), (-80, -40), 0.5), "pro-actor": ((-60, -50), (-85, -80), 0.2),
              "pro-collect": ((-70, -30), (-90, -50), 0.3), "pro-scratch": ((-150, -140), (-90, -89), 0.0)}
    for preset, (pos, ori, xy) in curves.items():
        _evaluate_fake_run(runs, f"{preset}-s123", [-1.0], task="pro")
        _evaluate_kt_progress(runs / f"{preset}-s123", pos, ori, xy)
    out = evaluate.figure(evaluate.Tables(runs, progress=False), "kt", tmp_path / "fig")
    assert _evaluate_kt_claims(out) == ["holds"] * 5, out
    assert "last orientation error ACTOR-CRITIC 87.5" in out  # 40 - r_ori; r_ori -55 .. -40 (mean -47.5)
    assert (tmp_path / "fig" / "figure_kt.png").stat().st_size > 10_000
    # first 10 epochs of pos: AC -40 .. -32.5 (mean -36.25); 'last pose' of SCRATCH: -229 .. -229.5
    assert "ACTOR-CRITIC -36.2" in out or "ACTOR-CRITIC -36.3" in out
    _evaluate_kt_progress(runs / "pro-actor-s123", (-30, -10), (-60, -30), 0.6)  # ACTOR now the best
    out = evaluate.figure(evaluate.Tables(runs, progress=False), "kt", tmp_path / "fig")
    assert _evaluate_kt_claims(out) == ["holds", "does", "does", "holds", "does"], out
    _evaluate_kt_progress(runs / "pro-collect-s123", (-150, -140), (-90, -89), 0.0)  # COLLECT = SCRATCH
    out = evaluate.figure(evaluate.Tables(runs, progress=False), "kt", tmp_path / "fig")
    assert _evaluate_kt_claims(out) == ["within", "does", "does", "within", "does"], out
    # hand cases: [1, 2, 3] has SD 1, so its SE against a constant is 1 / sqrt(3) = 0.577
    assert evaluate._above(np.array([1.0, 2, 3]), [np.zeros(3)]) == "holds"  # gap 2 > 2 x 0.577
    assert evaluate._above(np.array([1.0, 2, 3]), [np.full(3, 1.5)]) == "within noise"  # 0.5 < 1.15
    assert evaluate._above(np.zeros(3), [np.array([1.0, 2, 3])]) == "does not hold"
    # ACTOR-CRITIC trained on to 100 epochs, its later ones far worse: the verdicts judge the 25
    # epochs all four runs have, so they do not move; the figure draws all 100 on the epoch axis
    _evaluate_kt_progress(runs / "pro-collect-s123", (-70, -30), (-90, -50), 0.3)
    _evaluate_kt_progress(runs / "pro-actor-s123", (-60, -50), (-85, -80), 0.2)
    with open(runs / "pro-actor-critic-s123" / "progress.csv", "a") as f:
        f.writelines(f"{e},{(e + 1) * 9900},1.0,0.0,0.0,-500,-90,-590,{math.radians(130)}\n"
                     for e in range(25, 100))
    seen = _spy_on_plot(monkeypatch)
    out = evaluate.figure(evaluate.Tables(runs, progress=False), "kt", tmp_path / "fig")
    assert "of the 25 epochs all four runs have" in out
    assert _evaluate_kt_claims(out) == ["holds"] * 5 and len(seen["panels"]) == 4
    x, _, _ = seen["panels"][0][3]["ACTOR-CRITIC"]
    assert list(x) == list(range(100)) and "epoch" in seen["panels"][0][1]
    shutil.rmtree(runs / "pro-collect-s123")
    out = evaluate.figure(evaluate.Tables(runs, progress=False), "kt", tmp_path / "fig")
    assert "need all four runs (missing: COLLECT)" in out and "holds" not in out


def test_evaluate_orientation_trend_is_the_least_squares_line_of_the_last_50_epochs():
    """ori_trend fits the last 50 epochs of the test episodes' orientation error (progress.csv radians,
    fitted in degrees): on y = 120 - 0.2 e + (-1)^e over epochs 0-59 it equals scipy's linregress on
    epochs 10-59 (slope x 10 per 10 epochs, its standard error x 10, and the epoch (75.8 - a) / b at
    which the line reaches the paper's 75.8 deg); a level curve is called flat and never reaches it."""
    e = np.arange(60.0)
    y = 120 - 0.2 * e + (-1.0) ** e
    tr = evaluate.ori_trend({"epoch": e, "ori_error": np.radians(y)})
    fit = scipy.stats.linregress(e[10:], y[10:])
    assert (tr["first"], tr["last"]) == (10, 59)
    assert tr["slope"] == pytest.approx(10 * fit.slope) and tr["se"] == pytest.approx(10 * fit.stderr)
    assert tr["reach_epoch"] == pytest.approx((75.8 - fit.intercept) / fit.slope)
    line = evaluate.ori_trend_line("run", {"epoch": e, "ori_error": np.radians(y)})
    assert f"slope {10 * fit.slope:+.2f} +- {10 * fit.stderr:.2f} deg per 10 epochs" in line
    assert "flat" not in line
    level = {"epoch": e, "ori_error": np.radians(100 - (-1.0) ** e)}  # a slope of +0.02 per 10 epochs
    assert evaluate.ori_trend(level)["reach_epoch"] is None
    flat = evaluate.ori_trend_line("run", level)
    assert "flat" in flat and "never reaches 75.8" in flat
    assert evaluate.ori_trend({"epoch": e[:2], "ori_error": y[:2]}) is None


def test_evaluate_kt_orientation_pairs_actor_critic_and_collect(tmp_path):
    """--figure kt's ACTOR-CRITIC vs COLLECT part: test-episode orientation error paired by epoch over
    the epochs both runs have (ACTOR-CRITIC 40 epochs at 100 deg, COLLECT 30 at 90: the last 10 of
    the 30 common give COLLECT minus ACTOR-CRITIC -10.0 +- 0.0, 'does not hold'), and the 15-trajectory
    dev_angle of the kept epochs both have a sitting file for: ACTOR-CRITIC 100, 110, 120 / COLLECT 90,
    95, 115 deg at epoch 25 give d = -10, -15, -5 (mean -10.0, SE 5 / sqrt(3) = 2.9); tilt 60, 60, 60 /
    70, 70, 73 give +11.0 +- 1.0 ('holds'). An epoch with one side's file only is left out."""
    runs = tmp_path / "runs"
    for preset, err, epochs in (("pro-actor-critic", 100, 40), ("pro-collect", 90, 30)):
        folder = runs / f"{preset}-s123"
        folder.mkdir(parents=True)
        with open(folder / "progress.csv", "w") as f:
            f.write("epoch,env_steps,reward_pose,ori_error\n")
            f.writelines(f"{e},{e},-1,{math.radians(err)}\n" for e in range(epochs))
    ac, co = runs / "pro-actor-critic-s123", runs / "pro-collect-s123"
    for folder, angles, tilts in ((ac, (100, 110, 120), (60, 60, 60)), (co, (90, 95, 115), (70, 70, 73))):
        eps = [{"ori_dev_deg": a, "tilt_dev_deg": t, "trajectory": [[0, [0, 0, 0.05 * i]]]}
               for i, (a, t) in enumerate(zip(angles, tilts))]
        (folder / "eval-e25-official.json").write_text(json.dumps({"physics": "official", "seed": 0,
                                                                   "episodes": eps}))
    (ac / "eval-e10-official.json").write_text((ac / "eval-e25-official.json").read_text())
    cols = {k: evaluate.read_progress(f / "progress.csv") for k, f in (("ACTOR-CRITIC", ac), ("COLLECT", co))}
    for c in cols.values():
        c["ori_error_deg"] = np.degrees(c["ori_error"])
    lines = evaluate.kt_orientation(evaluate.Tables(runs, progress=False), cols)
    last = next(x for x in lines if "last 10 of the 30 common epochs" in x)
    assert last.split()[:3] == ["does", "not", "hold"] and "-10.0 +- 0.0 deg" in last
    rrc = [x for x in lines if "15 RRC trajectories" in x]
    assert len(rrc) == 2 and all("at epoch 25" in x for x in rrc)
    assert "ori_dev_deg COLLECT minus ACTOR-CRITIC -10.0 +- 2.9 deg" in rrc[0] and rrc[0].split()[0] == "does"
    assert "tilt_dev_deg COLLECT minus ACTOR-CRITIC +11.0 +- 1.0 deg" in rrc[1]
    assert rrc[1].split()[0] == "holds"
    assert any(x.strip().startswith("ACTOR-CRITIC: orientation error over epochs 0-39") for x in lines)


def test_evaluate_missing_kt_runs_copy_the_teacher_and_budget_of_an_existing_one(tmp_path):
    runs = tmp_path / "runs"
    teacher = tmp_path / "kt-teacher.pt"
    teacher.write_bytes(b"a teacher file the ACTOR-CRITIC run below names")
    _evaluate_fake_run(runs, "pro-scratch-s123", [-1.0], epochs=2, task="pro",
                       config={"workers": 1, "physics": "fast", "teacher": None})
    t = evaluate.Tables(runs, progress=False)
    resume = ["python", "train.py", "--resume", str(runs / "pro-scratch-s123")]
    assert t.train_command("pro-scratch", 123) == resume
    # the scratch run names no teacher: the shipped policy teaches, with the scratch run's budget
    # (a run made before --agents had one agent per worker: --agents 0)
    assert t.train_command("pro-actor", 123)[-10:] == ["--workers", "1", "--agents", "0", "--physics", "fast",
                                                       "--epochs", "2", "--teacher",
                                                       evaluate.rel(evaluate.PRETRAINED)]
    _evaluate_fake_run(runs, "pro-actor-critic-s123", [-1.0], epochs=40, task="pro",
                       config={"workers": 1, "agents": 8, "physics": "fast", "teacher": str(teacher)})
    # the first existing run in Table 4's order (ACTOR-CRITIC) sets teacher and budget
    assert t.train_command("pro-collect", 123)[-10:] == ["--workers", "1", "--agents", "8", "--physics",
                                                         "fast", "--epochs", "40", "--teacher", str(teacher)]
    assert "--teacher" not in t.train_command("position", 0)
    assert "--epochs" not in t.train_command("fig2-ii", 0)


def test_evaluate_kt_teacher_is_the_runs_then_shipped_then_position_run(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    t = evaluate.Tables(runs, progress=False)
    assert t.teacher() == evaluate.PRETRAINED  # no KT run yet: the shipped policy teaches
    assert t.train_command("pro-actor", 123)[-2:] == ["--teacher", evaluate.rel(evaluate.PRETRAINED)]
    monkeypatch.setattr(evaluate, "PRETRAINED", tmp_path / "absent.pt")
    t = evaluate.Tables(runs, progress=False)
    assert t.teacher() is None and t.missing == [f"python train.py --preset position --seed 123 --run-dir "
                                                 f"{runs} --name position-s123"]
    assert t.train_command("pro-collect", 123)[-1] == str(runs / "position-s123" / "checkpoint.pt")
    gone = str(tmp_path / "gone.pt")
    _evaluate_fake_run(runs, "pro-actor-s123", [-1.0], task="pro", config={"teacher": gone})
    assert t.teacher() is None  # a teacher file that no longer exists is not used
    _evaluate_fake_run(runs, "mine", [-1.0])
    mine = {"teacher": str(runs / "mine" / "checkpoint.pt")}
    (runs / "pro-actor-s123" / "config.json").write_text(json.dumps(mine))
    assert t.teacher() == runs / "mine" / "checkpoint.pt"


def test_evaluate_learning_curve_panels_from_progress(tmp_path, monkeypatch):
    """--curve draws one panel per logged column with data; a column added on resume (blank cells in
    the early rows) still gets its panel, an all-blank one does not."""
    run = tmp_path / "position-s0"
    run.mkdir()
    (run / "progress.csv").write_text("epoch,env_steps,wall_time,success_rate,test_score,xy_success,"
                                      "ori_error\n"
                                      "0,1000,1.0,0.0,-100,,\n1,2000,2.0,0.0,-90,,\n2,3000,3.0,0.1,-80,0.4,\n")
    seen = _spy_on_plot(monkeypatch)
    msg = evaluate.learning_curve(run)
    assert [p[2] for p in seen["panels"]] == ["success_rate", "xy_success", "test_score"]
    x, y, _ = seen["panels"][1][3]["position-s0"]
    assert list(x) == [1000, 2000, 3000] and np.isnan(y[:2]).all() and y[2] == 0.4
    assert (run / "learning_curve.png").stat().st_size > 1000
    assert "3 epochs" in msg and "3,000 env steps" in msg
    with pytest.raises(ddpg.UsageError):
        evaluate.learning_curve(tmp_path / "missing")
    pro = tmp_path / "pro-actor-critic-s123"  # a Pro run (it logs reward_ori): the KT panels
    pro.mkdir()
    (pro / "progress.csv").write_text("epoch,env_steps,success_rate,xy_success,test_score,reward_pos,"
                                      "reward_ori,reward_pose,ori_success,q_mean\n"
                                      "0,79200,0.0,0.7,-900,-100,-89,-189,0.03,-12\n")
    evaluate.learning_curve(pro)
    assert [p[2] for p in seen["panels"]] == ["success_rate", "ori_success", "xy_success", "reward_pos",
                                              "reward_ori", "reward_pose", "q_mean"]


def test_evaluate_compare_curves_two_runs_per_agent_and_trend(tmp_path, monkeypatch):
    """--curve RUN1 RUN2: both runs' Figure 2 measures, x in all and per agent (--agents, or the
    workers of a run made before it); the trend line is the mean of the raw points within
    +-TREND_STEPS / 2 env steps (hand-computed), blank cells skipped."""
    w = evaluate.TREND_STEPS
    header = "epoch,env_steps,success_rate,xy_success,airborne_last,test_score\n"
    runs = {"old": ({"workers": 2}, [(0, 0.0, ""), (w / 4, 0.2, ""), (w, 0.4, 0.1), (2 * w, 1.0, 0.0)]),
            "new": ({"workers": 2, "agents": 8}, [(0, 0.1, 0.0), (w, 0.3, 0.5)])}
    for name, (cfg, rows) in runs.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(cfg))
        (tmp_path / name / "progress.csv").write_text(header + "".join(
            f"{i},{x:.0f},{y},{y},{a},-1\n" for i, (x, y, a) in enumerate(rows)))
    assert evaluate.run_agents(tmp_path / "old") == 2 and evaluate.run_agents(tmp_path / "new") == 8
    cols = evaluate.read_progress(tmp_path / "old" / "progress.csv")
    np.testing.assert_allclose(evaluate.trend(cols["env_steps"], cols["success_rate"]),
                               [0.1, 0.1, 0.4, 1.0])  # x=0 and w/4 average each other; w, 2w alone
    air = evaluate.trend(cols["env_steps"], cols["airborne_last"])
    assert np.isnan(air[:2]).all() and list(air[2:]) == [0.1, 0.0]
    out, seen = tmp_path / "fig" / "cmp.png", _spy_on_plot(monkeypatch)
    msg = evaluate.compare_curves([tmp_path / "old", tmp_path / "new"], out)
    assert out.stat().st_size > 1000 and seen["per_row"] == 2  # a row per measure: in all | per agent
    in_all, per_agent = seen["panels"][:2]
    assert in_all[:3] == ("success_rate vs env steps in all", "environment steps in all", "success_rate")
    assert per_agent[1] == "environment steps per agent" and len(seen["panels"]) == 2 * 4
    x, y, _, tr = per_agent[3]["new, 8 agents"]
    assert list(x) == [0, w / 8] and list(y) == [0.1, 0.3] and list(tr) == [0.1, 0.3]
    assert list(in_all[3]["old, 2 agents"][0]) == [0, w / 4, w, 2 * w]
    assert f"new: success_rate trend 0.300 at {w:,} env steps ({w // 8:,} per agent)" in msg, msg
    assert f"old: success_rate trend 1.000 at {2 * w:,} env steps ({w:,} per agent)" in msg, msg
    assert evaluate.main(["--curve", str(tmp_path / "old"), str(tmp_path / "missing"),
                          "--out-dir", str(tmp_path)]) == 2


# ================================================================================================
# README: every command it shows
# ================================================================================================


class _Parsed(Exception):
    """Raised by the patched ArgumentParser.parse_args once a command line has parsed."""


def _readme_commands():
    """(line, argv) for every `python X.py ...` / `torchrun ... X.py ...` line in the README's code
    blocks (fenced or indented), continuation lines joined, comments dropped; placeholders
    expanded: CKPT -> the shipped policy, `a|b|c` -> each choice, `[--flag]` -> with the flag."""
    text = (Path(__file__).resolve().parent / "README.md").read_text()
    lines, fenced = [], False
    for raw in text.splitlines():
        if raw.startswith("```"):
            fenced = not fenced
            continue
        if fenced or raw.startswith("    "):
            lines.append(raw.strip())
    joined, buf = [], ""
    for ln in lines:
        buf = f"{buf} {ln}".strip() if buf else ln
        if buf.endswith("\\"):
            buf = buf[:-1]
            continue
        joined.append(buf)
        buf = ""
    out = []
    for ln in joined:
        for part in ln.split("#")[0].split("&&"):
            words = part.split()
            script = next((w for w in words if w.endswith(".py")), None)
            if not words or words[0] not in ("python", "torchrun") or script is None or words[1] == "-m":
                continue
            args = [w.strip("[]") for w in words[words.index(script) + 1:]]
            args = [a.replace("CKPT", "pretrained/position.pt") for a in args]
            choices = next((a.split("|") for a in args if "|" in a), [None])
            for c in choices:
                out.append((ln, script, [c if "|" in a else a for a in args]))
    return out


_README_OUTPUT_FLAGS = ("--json", "--video", "--run-dir", "--name")  # paths a command creates


def test_readme_every_command_names_existing_paths_and_parses(monkeypatch):
    """Each command the README shows: every input path it names exists in the repository, and its
    command line parses (argparse of the script's own main, stopped right after parsing)."""
    import argparse

    root = Path(__file__).resolve().parent
    commands = _readme_commands()
    scripts = {s for _, s, _ in commands}
    assert {"train.py", "evaluate.py", "kt.py", "env.py", "ddpg.py", "her.py"} <= scripts
    real_parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise _Parsed(real_parse(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    modules = {"train.py": train, "evaluate.py": evaluate, "kt.py": kt, "env.py": env, "ddpg.py": ddpg,
               "her.py": her}
    for line, script, args in commands:
        for i, a in enumerate(args):
            if ("/" in a or a.endswith((".pt", ".json", ".csv"))) and (i == 0 or args[i - 1] not in
                                                                       _README_OUTPUT_FLAGS):
                assert (root / a).exists(), f"README command names a missing path {a}: {line}"
        with pytest.raises(_Parsed):
            try:
                modules[script].main(args)
            except SystemExit as e:
                if e.code == 0 and "--help" in args:  # argparse printed the help: it parsed
                    raise _Parsed(None) from None
                raise AssertionError(f"README command does not parse (exit {e.code}): {line}") from None


def _readme_setup_command(name):
    """The one command in the fenced block after <!-- setup:NAME --> in the README."""
    text = (Path(__file__).resolve().parent / "README.md").read_text()
    block = text.split(f"<!-- setup:{name} -->", 1)[1].split("```")[1]
    lines = [ln for ln in block.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0].strip()


def test_ci_runs_the_readme_set_up_commands_and_installs_nothing_else():
    """.ci/run installs nothing beyond pip itself and the README's install command (so CI fails
    whenever a newcomer would), and every tool the README's test command calls is pinned in
    requirements.txt, which the install command installs."""
    root = Path(__file__).resolve().parent
    install, test = _readme_setup_command("install"), _readme_setup_command("test")
    assert install.startswith("pip install -r requirements.txt")
    ci = [ln.split("#")[0].strip() for ln in (root / ".ci" / "run").read_text().splitlines()]
    installs = [ln for ln in ci if re.search(r"\b(pip|apt|apt-get|uv|conda)\b.*\binstall\b", ln)]
    assert installs == ["pip install --quiet --upgrade pip"], installs
    assert any("$install_cmd" in ln for ln in ci) and any("$test_cmd" in ln for ln in ci)
    pinned = {ln.split("==")[0].strip().lower() for ln in (root / "requirements.txt").read_text().splitlines()
              if "==" in ln and not ln.lstrip().startswith("#")}
    tools = set()
    for part in test.split("&&"):
        words = part.split()
        tools.add(words[2] if words[:2] == ["python", "-m"] else words[0])
    tools.discard("python")
    assert tools == {"ruff", "pytest"} and tools <= pinned, (tools, pinned)


@pytest.mark.slow
def test_readme_commands_print_no_third_party_banners():
    """Our modules import pybullet (and, in env.py's reference loop, the deprecated gym through
    trifinger_simulation) without their banners; control: a bare `import pybullet` prints one."""
    def output(code):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                           cwd=Path(__file__).resolve().parent)
        assert r.returncode == 0, r.stderr
        return r.stdout + r.stderr

    control = output("import pybullet, trifinger_simulation")  # the banners exist without quiet_output
    assert "pybullet build time" in control and "unmaintained" in control, control
    ours = output("import env, evaluate, kt, train\n"
                  "with env.quiet_output():\n    import trifinger_simulation\nprint('imported')")
    assert ours.strip() == "imported", ours

if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
