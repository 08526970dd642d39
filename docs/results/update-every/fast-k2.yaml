# fast (configs/fast.yaml) with env.update_every 2: the loop reconstruction, the re-scoring and the reward
# every 2 acquisitions. Only for the update_every study (docs/training.md).
name: fast-k2
device: cpu
scanner:
  sod_mm: 300.0
  sdd_mm: 1200.0
  det_rows: 256
  det_cols: 256
  pixel_mm: 1.6875
  binning: 4          # 64 x 64 images of 6.75 mm pixels; field of view about 108 mm
recon:
  # Tikhonov weight (relative to the mean row sum of A^T W A), tuned once on procedural
  # samples, never on paper-1 / paper-2 (rule: ctgym/ct/reconstruct.py; scripts/bench_recon_floor.py).
  tikhonov: 1.0e-3
  extent_mm: 100.0
  loop_shape: 32
  # The loop grid's voxels are 3.1 mm: its images are binned once more to 32 x 32 rays of 3.4 mm
  # at the isocentre (rays as far apart as voxels), and each new image gets one warm-started CG
  # iteration on the whole pool (the trade-off measured: docs/configs.md).
  loop_binning: 2
  loop_iterations: 1
  final_shape: 48
  iterations: 30
physics:
  photons_per_pixel: 20000.0
  scatter: true        # the panel's scatter, not corrected (docs/physics.md)
  supersample: 2       # measurements simulated on 96^3
sphere:
  scout_nside: 3
  loop_nside: 8
  r_deg: 10.0
  s: 20.0
  # The paper stops segmenting at 0.0005 % of a 288^3 volume (about 119 voxels); on a coarse
  # CPU grid that is below one voxel, so stop at 0.2 % (about 65 voxels of 32^3).
  segment_min_fraction: 0.002
acquisition:
  budget: 120
env:
  max_episode_steps: 200
  update_every: 2
