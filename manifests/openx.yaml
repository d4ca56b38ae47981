# Open X-Embodiment datasets that `vlcdata ingest openx` knows how to read.
#
# One entry per dataset directory name on gs://gresearch/robotics (= --data-dir layout <name>/<version>/).
# Fields:
#   version          version directory of the public release; the reader uses this version when present in
#                    --data-dir, else the newest version found there (--list shows which).
#   image_key        primary third-person camera, under steps/observation/
#   instruction      path of the per-step instruction feature and its encoding:
#                      string      tf string per step (steps/language_instruction or
#                                  steps/observation/natural_language_instruction)
#                      char_codes  int32[512] per step of Unicode code points, zero padded (language_table)
#                    The caption is the first non-empty instruction of the episode.
#   channel_order    rgb | bgr as stored (bgr frames are swapped to RGB on reading)
#   embodiment, fps  robot and control rate
#   language_subset  part of `--datasets language` (the language-annotated subset the paper trains on)
#
# Sources of the facts (per field unless an entry says otherwise):
#   [octo]      image_key: Octo's OXE configs, octo/data/oxe/oxe_dataset_configs.py ("primary" image key),
#               github.com/octo-models/octo (commit 241fb35); instruction paths and language_table's
#               char-code decoding: octo/data/oxe/oxe_standardization_transforms.py (same commit).
#   [lerobot]   fps: LeRobot's Open X port, lerobot/common/datasets/push_dataset_to_hub/openx/configs.yaml
#               (github.com/huggingface/lerobot); LeRobot's `bridge_openx` also gives bridge's camera `image`
#               (Octo's `bridge_dataset`/image_0 is Berkeley's own re-release, not the OXE directory).
#   [features]  instruction feature paths and dtypes, versions: the features.json / dataset_info.json of the
#               release as inventoried in github.com/felixmin/high-level-robot-planner
#               docs/openx_local_dataset_inventory.md (a mirror of gs://gresearch/robotics).
#   [colab]     versions: google-deepmind/open_x_embodiment colabs/Open_X_Embodiment_Datasets.ipynb,
#               dataset2path(): 0.1.0 for all but robo_net 1.0.0 and language_table 0.0.1 (the bucket now also
#               holds 0.1.0 of both [features]; the reader takes whichever the data dir has).
#   [sheet]     embodiment, citations: the OXE dataset spreadsheet linked from the open_x_embodiment README
#               (docs.google.com/spreadsheets/d/1rPBD77tk60AEIGZrGSODwyyzs5FgCU9Uz3h-3_t2A9g). The sheet could
#               not be fetched from this build environment: embodiment names are as recalled from it and should
#               be re-checked against it; per-dataset citations point at the sheet's citation column.
#   channel_order: neither Octo's configs/transforms nor LeRobot's port swaps channels for any dataset
#               listed here, so all are `rgb`; set `bgr` on an entry found to store BGR and the reader swaps.
#   language_subset: true for every dataset whose episodes carry a task instruction, except kuka (templated
#               instruction Octo deletes as uninformative; its 580k episodes alone would exceed the paper's
#               698k), and robo_net / stanford_mask_vit (generic, non-task instructions; the paper's Sawyer share
#               of 0.33% is consistent only with leaving these Sawyer-heavy datasets out - an inference).
#               Octo blanks the instruction of some small single-task datasets ("uninformative"), marked
#               `octo_blanks_language: true`; they are kept here (constant captions are still true captions).
# Datasets without a third-person camera (nyu_door_opening_surprising_effectiveness, berkeley_mvp, berkeley_rpt,
# dobbe: wrist only per [octo]), navigation (berkeley_gnm_*) and VQA (robot_vqa) datasets are not listed.

defaults:
  version: 0.1.0
  channel_order: rgb
  language_subset: true
  instruction: {path: steps/language_instruction, encoding: string}
  license: CC BY 4.0 (Open X-Embodiment release; see each dataset's own terms in the OXE spreadsheet)
  url: https://robotics-transformer-x.github.io/
  citation: |
    @misc{open_x_embodiment_rt_x_2023,
      title = {Open {X-E}mbodiment: Robotic Learning Datasets and {RT-X} Models},
      author = {{Open X-Embodiment Collaboration}},
      howpublished = {\url{https://arxiv.org/abs/2310.08864}},
      year = {2023},
      note = {Cite also the contributing dataset (OXE dataset spreadsheet, citation column)}
    }

datasets:
  fractal20220817_data:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Google Robot (RT-1)
    fps: 3
    url: https://arxiv.org/abs/2212.06817
  kuka:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: KUKA iiwa
    fps: 10
    language_subset: false
    octo_blanks_language: true
    url: https://arxiv.org/abs/1806.10293
  bridge:
    image_key: image          # [lerobot] bridge_openx; the OXE copy has a single camera `image`
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: WidowX
    fps: 5
    url: https://rail-berkeley.github.io/bridgedata/
  taco_play:
    image_key: rgb_static
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Franka
    fps: 15
    url: https://arxiv.org/abs/2209.08959
  jaco_play:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Jaco 2
    fps: 10
    url: https://github.com/clvrai/clvr_jaco_play_dataset
  berkeley_cable_routing:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Franka
    fps: 10
    octo_blanks_language: true
    url: https://sites.google.com/view/cablerouting
  roboturk:
    image_key: front_rgb
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Sawyer
    fps: 10
    octo_blanks_language: true
    url: https://roboturk.stanford.edu/
  viola:
    image_key: agentview_rgb
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Franka
    fps: 20
    octo_blanks_language: true
    url: https://ut-austin-rpl.github.io/VIOLA/
  berkeley_autolab_ur5:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: UR5
    fps: 5
    url: https://sites.google.com/view/berkeley-ur5/home
  toto:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Franka
    fps: 30
    octo_blanks_language: true
    url: https://toto-benchmark.org/
  language_table:
    version: 0.0.1            # [colab]; the bucket also holds 0.1.0 [features]
    image_key: rgb
    instruction: {path: steps/observation/instruction, encoding: char_codes}   # [octo] unicode_encode + split on \x00
    embodiment: xArm
    fps: 10
    url: https://interactive-language.github.io/
  columbia_cairlab_pusht_real:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: UR5
    fps: 10
    url: https://diffusion-policy.cs.columbia.edu/
  stanford_kuka_multimodal_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: KUKA iiwa
    fps: 20
    url: https://sites.google.com/view/visionandtouch
  nyu_rot_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: xArm
    fps: 3
    url: https://rot-robot.github.io/
  stanford_hydra_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 10
    octo_blanks_language: true
    url: https://sites.google.com/view/hydra-il-2023
  austin_buds_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 20
    octo_blanks_language: true
    url: https://ut-austin-rpl.github.io/BUDS-website/
  nyu_franka_play_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 3
    octo_blanks_language: true
    url: https://play-to-policy.github.io/
  maniskill_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka (simulated)
    fps: 20
    url: https://github.com/haosulab/ManiSkill2
  furniture_bench_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 10
    url: https://clvrai.github.io/furniture-bench/
  cmu_franka_exploration_dataset_converted_externally_to_rlds:
    image_key: highres_image
    embodiment: Franka
    fps: 10
    url: https://human-world-model.github.io/
  ucsd_kitchen_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: xArm
    fps: 2
  ucsd_pick_and_place_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: xArm
    fps: 3
    url: https://owmcorl.github.io/
  austin_sailor_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 20
    octo_blanks_language: true
    url: https://ut-austin-rpl.github.io/sailor/
  austin_sirius_dataset_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 20
    octo_blanks_language: true
    url: https://ut-austin-rpl.github.io/sirius/
  bc_z:
    image_key: image
    instruction: {path: steps/observation/natural_language_instruction, encoding: string}
    embodiment: Google Robot (Everyday Robots)
    fps: 10
    url: https://sites.google.com/view/bc-z/
  utokyo_pr2_opening_fridge_converted_externally_to_rlds:
    image_key: image
    embodiment: PR2
    fps: 10
  utokyo_pr2_tabletop_manipulation_converted_externally_to_rlds:
    image_key: image
    embodiment: PR2
    fps: 10
  utokyo_xarm_pick_and_place_converted_externally_to_rlds:
    image_key: image
    embodiment: xArm
    fps: 10
  utokyo_xarm_bimanual_converted_externally_to_rlds:
    image_key: image
    embodiment: xArm (bimanual)
    fps: 10
  robo_net:
    version: 1.0.0            # [colab]; the bucket also holds 0.1.0 [features]
    image_key: image
    embodiment: multiple (Sawyer, WidowX, Franka, Baxter, ...)
    fps: 1
    language_subset: false
    url: https://www.robonet.wiki/
  kaist_nonprehensile_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 10
  stanford_mask_vit_converted_externally_to_rlds:
    image_key: image
    embodiment: Sawyer
    fps: 10                   # not in [lerobot]; assumed like its RoboNet-style collection
    language_subset: false
    url: https://arxiv.org/abs/2206.11894
  tokyo_u_lsmo_converted_externally_to_rlds:
    image_key: image
    embodiment: Cobotta
    fps: 10
  dlr_sara_pour_converted_externally_to_rlds:
    image_key: image
    embodiment: DLR SARA
    fps: 10
  dlr_sara_grid_clamp_converted_externally_to_rlds:
    image_key: image
    embodiment: DLR SARA
    fps: 10
  dlr_edan_shared_control_converted_externally_to_rlds:
    image_key: image
    embodiment: DLR EDAN
    fps: 5
  asu_table_top_converted_externally_to_rlds:
    image_key: image
    embodiment: UR5
    fps: 12.5
  stanford_robocook_converted_externally_to_rlds:
    image_key: image_1
    embodiment: Franka
    fps: 5
    url: https://hshi74.github.io/robocook/
  imperialcollege_sawyer_wrist_cam:
    image_key: image
    embodiment: Sawyer
    fps: 10
  iamlab_cmu_pickup_insert_converted_externally_to_rlds:
    image_key: image
    embodiment: Franka
    fps: 20
  uiuc_d3field:
    image_key: image_1
    embodiment: Kinova Gen3
    fps: 1
    url: https://robopil.github.io/d3fields/
  utaustin_mutex:
    image_key: image
    embodiment: Franka
    fps: 20
    octo_blanks_language: true
    url: https://ut-austin-rpl.github.io/MUTEX/
  berkeley_fanuc_manipulation:
    image_key: image
    embodiment: Fanuc Mate
    fps: 10
  cmu_playing_with_food:
    version: 1.0.0            # [features]
    image_key: image
    embodiment: Franka
    fps: 10
  cmu_play_fusion:
    image_key: image
    embodiment: Franka
    fps: 5
    url: https://play-fusion.github.io/
  cmu_stretch:
    image_key: image
    embodiment: Hello Stretch
    fps: 10
