# One split of navagent-gpu on Kubernetes: an Indexed Job with one shard per completion index,
# and a merge Job that waits for every shard's marker, then joins and scores them (README,
# "Sweeps on a cluster"). Shards and the merged file go to one ReadWriteMany volume.
#
#   kubectl apply -f deploy/k8s/run-split.yaml
#   kubectl logs -f job/navagent-merge-split      # TC / SPD / KPA as `eval` prints them
#
# To change the number of shards, set completions, parallelism and SHARDS (both Jobs) to the
# same N. The image is the repository's Dockerfile (lavapipe inside; the NVIDIA device plugin
# and container toolkit give it the node's GPU through Vulkan). A failed pod is retried and
# resumes its shard (--resume keeps the episodes it had finished).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: navagent-runs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: navagent-run-split
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimit: 16
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: navagent-gpu:latest
          command: ["/bin/sh", "-c"]
          args:
            - >-
              mkdir -p "/runs/$RUN_NAME" &&
              navagent-gpu run $RUN_ARGS --shard "$JOB_COMPLETION_INDEX/$SHARDS" --resume --quiet
              --out "/runs/$RUN_NAME/shard-$JOB_COMPLETION_INDEX-of-$SHARDS.jsonl" &&
              touch "/runs/$RUN_NAME/shard-$JOB_COMPLETION_INDEX-of-$SHARDS.done"
          env:
            - name: SHARDS
              value: "8"
            - name: RUN_NAME
              value: m2s-unseen-dev
            - name: RUN_ARGS
              value: --data-dir /data/datasets --dataset map2seq --scenario unseen --split dev
            # Vulkan on an NVIDIA GPU needs the graphics capability, not only compute.
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: compute,utility,graphics
          resources:
            limits:
              nvidia.com/gpu: 1
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: data
              mountPath: /data
              readOnly: true
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: navagent-runs
        - name: data
          persistentVolumeClaim:
            claimName: navagent-data
            readOnly: true
---
apiVersion: batch/v1
kind: Job
metadata:
  name: navagent-merge-split
spec:
  completions: 1
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: navagent-gpu:latest
          command: ["/bin/sh", "-c"]
          args:
            - >-
              parts="";
              for k in $(seq 0 $((SHARDS - 1))); do
              while [ ! -e "/runs/$RUN_NAME/shard-$k-of-$SHARDS.done" ]; do sleep 30; done;
              parts="$parts /runs/$RUN_NAME/shard-$k-of-$SHARDS.jsonl";
              done;
              navagent-gpu merge --out "/runs/$RUN_NAME/trajectories.jsonl"
              --metrics-out "/runs/$RUN_NAME/metrics.json" $parts
          env:
            - name: SHARDS
              value: "8"
            - name: RUN_NAME
              value: m2s-unseen-dev
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: data
              mountPath: /data
              readOnly: true
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: navagent-runs
        - name: data
          persistentVolumeClaim:
            claimName: navagent-data
            readOnly: true
