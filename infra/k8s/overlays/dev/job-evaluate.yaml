- op: replace
  path: /spec/entrypoint
  value: python -m jobs.evaluate --checkpoint /mnt/shared/runs/dev-small/deploy --output /mnt/shared/eval/dev-small --suite procedural --episodes 10 --runs 1 --workers 8 --mode shared --policy-gpus 1
- {op: replace, path: /spec/activeDeadlineSeconds, value: 7200}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "8"}
