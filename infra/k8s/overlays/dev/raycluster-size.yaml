# Dev node sizes: head 2 CPU / 8 GiB; cpu-workers 4 CPU / 16 GiB (max 2); gpu-workers 1 GPU, 8 CPU / 48 GiB (max 1).
- op: replace
  path: /spec/headGroupSpec/template/spec/containers/0/resources
  value:
    requests: {cpu: "2", memory: 8Gi}
    limits: {cpu: "2", memory: 8Gi}
- {op: replace, path: /spec/headGroupSpec/template/spec/volumes/1/emptyDir/sizeLimit, value: 2Gi}
- {op: replace, path: /spec/workerGroupSpecs/0/maxReplicas, value: 2}
- op: replace
  path: /spec/workerGroupSpecs/0/rayStartParams
  value:
    num-cpus: "4"
    resources: '"{\"mobilewam_cpu\": 4}"'
- op: replace
  path: /spec/workerGroupSpecs/0/template/spec/containers/0/resources
  value:
    requests: {cpu: "4", memory: 16Gi}
    limits: {cpu: "4", memory: 16Gi}
- {op: replace, path: /spec/workerGroupSpecs/0/template/spec/volumes/1/emptyDir/sizeLimit, value: 4Gi}
- {op: replace, path: /spec/workerGroupSpecs/1/maxReplicas, value: 1}
- op: replace
  path: /spec/workerGroupSpecs/1/template/spec/containers/0/resources
  value:
    requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
    limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
- {op: replace, path: /spec/workerGroupSpecs/1/template/spec/volumes/1/emptyDir/sizeLimit, value: 8Gi}
