- op: replace
  path: /spec/entrypoint
  value: python -m jobs.train --data /mnt/shared/datasets/sim-settable --out /mnt/shared/runs/mobilewam-full --config paper --workers 32 --gpu --init-world /mnt/shared/models/Wan2.2-TI2V-5B-Diffusers --auto-resume
- op: replace
  path: /metadata/annotations/mobilewam.dev~1worker-resources
  value: '{"CPU": 8, "GPU": 1, "mobilewam_gpu": 0.001}'
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "32"}
