- op: replace
  path: /spec/entrypoint
  value: python -m jobs.train --data /mnt/shared/datasets/sim-settable --output /mnt/shared/runs/dev-small --preset small --num-workers 1
- {op: replace, path: /spec/activeDeadlineSeconds, value: 28800}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "1"}
