# The run folder. Process 0 alone writes it (run.json, checkpoints, metrics, the audit log);
# every pod mounts it because an indexed Job has one pod template, so the claim must be
# ReadWriteMany (NFS, CephFS, EFS, Filestore, ...). Pick the storage class of your cluster.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: defoneos-runs
  labels:
    app.kubernetes.io/name: defoneos-train
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
