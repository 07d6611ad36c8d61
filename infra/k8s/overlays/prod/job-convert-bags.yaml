# 32 GPU encoders: all four 8-GPU nodes, brought up before the job starts.
- op: replace
  path: /spec/entrypoint
  value: python -m jobs.convert_bags /mnt/shared/bags/arx-lift2/*.bag --robot arx_lift2 --out /mnt/shared/datasets/real-arx-lift2 --vae /mnt/shared/models/Wan2.2-TI2V-5B-Diffusers --workers 32 --quiet
- {op: replace, path: /spec/rayClusterSpec/workerGroupSpecs/1/replicas, value: 4}
- {op: replace, path: /spec/rayClusterSpec/workerGroupSpecs/1/minReplicas, value: 4}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "32"}
