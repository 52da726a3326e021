# One training run over several hosts: an indexed Job with one pod (one JAX process) per host,
# each with all of its host's GPUs. The completion index is the process id; process 0 is the
# coordinator (the headless Service in service.yaml gives it a stable DNS name) and the only
# process that writes the run folder. completions, parallelism and DEFONEOS_NUM_PROCESSES must
# agree (tests/test_k8s.py checks it). A JAX multi-process run cannot lose a process and go on,
# so nothing is retried: after a failure, run the Job again with --resume (the checkpoint is on
# the claim).
apiVersion: batch/v1
kind: Job
metadata:
  name: defoneos-train
  labels:
    app.kubernetes.io/name: defoneos-train
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  backoffLimit: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: defoneos-train
    spec:
      subdomain: defoneos-train  # the Service's name: pods resolve as defoneos-train-<index>.defoneos-train
      restartPolicy: Never
      containers:
        - name: train
          image: defoneos-mava:latest  # the project with jax[cuda13]==0.11.2; see docs/training.md
          command: [python, -m, defoneos_mava.train]
          args:
            - --distributed
            - --preset=full
            - --curriculum=/config/curriculum.yaml
            - --output=/runs/counter-drone-v1
            - --no-progress
          env:
            - name: DEFONEOS_COORDINATOR
              value: defoneos-train-0.defoneos-train:1234
            - name: DEFONEOS_NUM_PROCESSES
              value: "2"
            - name: DEFONEOS_PROCESS_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          ports:
            - name: coordinator
              containerPort: 1234
          resources:
            limits:
              nvidia.com/gpu: "8"
            requests:
              nvidia.com/gpu: "8"
              cpu: "16"
              memory: 128Gi
          volumeMounts:
            - name: curriculum
              mountPath: /config
              readOnly: true
            - name: runs
              mountPath: /runs
            - name: dshm  # NCCL's shared-memory transport between the GPUs of a host
              mountPath: /dev/shm
      volumes:
        - name: curriculum
          configMap:
            name: defoneos-curriculum
        - name: runs
          persistentVolumeClaim:
            claimName: defoneos-runs
        - name: dshm
          emptyDir:
            medium: Memory
