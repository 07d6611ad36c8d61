- op: replace
  path: /spec/entrypoint
  value: python -m jobs.train --data /mnt/shared/datasets/sim-settable --out /mnt/shared/runs/dev-small --config small --workers 1 --gpu --auto-resume
- {op: replace, path: /spec/activeDeadlineSeconds, value: 28800}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "1"}
