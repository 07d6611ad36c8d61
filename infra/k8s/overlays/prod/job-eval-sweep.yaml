- op: replace
  path: /spec/entrypoint
  value: python -m jobs.eval_sweep --sweep-file /mnt/shared/sweeps/table2/entries.yaml --output /mnt/shared/eval/table2 --suite mshab --episodes 100 --runs 3 --workers 768 --mode shared --policy-gpus 1
- {op: replace, path: /metadata/annotations/mobilewam.dev~1workers, value: "768"}
