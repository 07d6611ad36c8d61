# Use your ReadWriteMany storage class (NFS, Filestore, EFS, CephFS ...).
- {op: add, path: /spec/storageClassName, value: shared-rwx}
- {op: replace, path: /spec/resources/requests/storage, value: 20Ti}
