# The paper's data: every SetTable subtask, encoded with the real Wan2.2 VAE on the GPU workers (training refuses
# debug latents for a pretrained world expert), one augmented copy per sample (the paper preset draws it with p=0.5).
- op: replace
  path: /spec/entrypoint
  value: python -m jobs.gen_sim --output /mnt/shared/datasets/sim-settable --workers 512 --vae /mnt/shared/models/Wan2.2-TI2V-5B-Diffusers --quiet
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "512"}
