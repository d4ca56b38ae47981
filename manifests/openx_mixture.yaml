# Sampling weights of the `openx` recipe's training mixture (`vlcmodel train --mixture`), one per Open X
# dataset directory name of manifests/openx.yaml.
#
# Source: Octo's "magic soup", OXE_MAGIC_SOUP in octo/data/oxe/oxe_dataset_mixes.py
# (github.com/octo-models/octo, commit cdee00c). Octo names Berkeley's own Bridge re-release `bridge_dataset`;
# here its weight goes to the OXE directory `bridge` (the same robot and tasks). Octo then multiplies each weight
# by the dataset's size (make_interleaved_dataset, balance_weights=True); `vlcmodel train --mixture` samples by
# weight alone, so `scale_by_episodes: true` below makes the recipe do that multiplication with the episode
# counts of the ingest's manifest (the magic soup's own convention), and `false` samples by these numbers as
# they are.
#
# The paper trains on the language-annotated subset (`vlcdata ingest openx --datasets language`); datasets of
# that subset that the magic soup leaves out get `default_weight`. A dataset absent from the ingest is skipped.

scale_by_episodes: true
default_weight: 1.0
weights:
  fractal20220817_data: 0.54087122203
  kuka: 0.8341046294
  bridge: 1.0
  taco_play: 2.0
  jaco_play: 1.0
  berkeley_cable_routing: 1.0
  roboturk: 2.0
  viola: 2.0
  berkeley_autolab_ur5: 2.0
  toto: 1.0
  language_table: 0.1
  stanford_hydra_dataset_converted_externally_to_rlds: 2.0
  austin_buds_dataset_converted_externally_to_rlds: 1.0
  nyu_franka_play_dataset_converted_externally_to_rlds: 3.0
  furniture_bench_dataset_converted_externally_to_rlds: 0.1
  ucsd_kitchen_dataset_converted_externally_to_rlds: 2.0
  austin_sailor_dataset_converted_externally_to_rlds: 1.0
  austin_sirius_dataset_converted_externally_to_rlds: 1.0
  bc_z: 0.2
  dlr_edan_shared_control_converted_externally_to_rlds: 1.0
  iamlab_cmu_pickup_insert_converted_externally_to_rlds: 1.0
  utaustin_mutex: 1.0
  berkeley_fanuc_manipulation: 2.0
  cmu_stretch: 1.0
