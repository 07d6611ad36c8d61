# Prod node sizes: head 8 CPU / 32 GiB; cpu-workers 32 CPU / 128 GiB (max 32);
# gpu-workers 8 GPU, 96 CPU / 1000 GiB (max 4, one pod per 8-GPU node).
- op: replace
  path: /spec/headGroupSpec/template/spec/containers/0/resources
  value:
    requests: {cpu: "8", memory: 32Gi}
    limits: {cpu: "8", memory: 32Gi}
- {op: replace, path: /spec/headGroupSpec/template/spec/volumes/1/emptyDir/sizeLimit, value: 8Gi}
- {op: replace, path: /spec/workerGroupSpecs/0/maxReplicas, value: 32}
- op: replace
  path: /spec/workerGroupSpecs/0/rayStartParams
  value:
    num-cpus: "32"
    resources: '"{\"mobilewam_cpu\": 32}"'
- op: replace
  path: /spec/workerGroupSpecs/0/template/spec/containers/0/resources
  value:
    requests: {cpu: "32", memory: 128Gi}
    limits: {cpu: "32", memory: 128Gi}
- {op: replace, path: /spec/workerGroupSpecs/0/template/spec/volumes/1/emptyDir/sizeLimit, value: 32Gi}
- {op: replace, path: /spec/workerGroupSpecs/1/maxReplicas, value: 4}
- op: replace
  path: /spec/workerGroupSpecs/1/rayStartParams
  value:
    num-cpus: "96"
    num-gpus: "8"
    resources: '"{\"mobilewam_gpu\": 8}"'
- op: replace
  path: /spec/workerGroupSpecs/1/template/spec/containers/0/resources
  value:
    requests: {cpu: "96", memory: 1000Gi, nvidia.com/gpu: "8"}
    limits: {cpu: "96", memory: 1000Gi, nvidia.com/gpu: "8"}
- {op: replace, path: /spec/workerGroupSpecs/1/template/spec/volumes/1/emptyDir/sizeLimit, value: 256Gi}
