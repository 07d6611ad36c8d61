# Shared volume: datasets, checkpoints, evaluation outputs and caches, mounted at /mnt/shared in every pod.
# ReadWriteMany (NFS / Filestore / EFS / CephFS class); jobs can use object-store URLs (s3://, gs://) instead.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mobilewam-shared
  labels:
    app.kubernetes.io/name: mobilewam
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Ti
