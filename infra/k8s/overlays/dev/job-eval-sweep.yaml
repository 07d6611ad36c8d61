- op: replace
  path: /spec/entrypoint
  value: python -m jobs.eval_sweep --sweep-file /mnt/shared/sweeps/dev/entries.yaml --output /mnt/shared/eval/dev-sweep --suite procedural --episodes 10 --runs 1 --workers 8 --mode shared --policy-gpus 1
- {op: replace, path: /spec/activeDeadlineSeconds, value: 14400}
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "8"}
