# Simulated vehicles as an Indexed Job: pod i holds shard i of FEDVRU_NUM_SHARDS (= completions)
# and presents token vehicle-i. A vehicle exits 0 when the server says the federation finished,
# so the Job completes with the federation; a crashed vehicle is restarted in place.
# Scale the fleet by raising completions, parallelism and FEDVRU_NUM_SHARDS together (and
# issue that many tokens: kustomization.yaml).
apiVersion: batch/v1
kind: Job
metadata:
  name: fedvru-vehicles
  labels:
    app.kubernetes.io/name: fedvru
    app.kubernetes.io/component: vehicle
spec:
  completionMode: Indexed
  completions: 5
  parallelism: 5
  backoffLimit: 20
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fedvru
        app.kubernetes.io/component: vehicle
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: vehicle
          image: fedvru:dev
          imagePullPolicy: IfNotPresent
          args: ["client"]
          env:
            # The completion index (what JOB_COMPLETION_INDEX holds) picks the shard and the
            # token; it is read from the annotation so that later variables can refer to it.
            - name: FEDVRU_SHARD_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: FEDVRU_NUM_SHARDS
              value: "5"
            - name: FEDVRU_TOKEN_FILE
              value: /var/lib/fedvru/tokens/vehicle-$(FEDVRU_SHARD_INDEX)
            - name: FEDVRU_SERVER_ADDRESS
              value: fedvru-server:50051
            - name: FEDVRU_TLS_CA_FILE
              value: /var/lib/fedvru/ca/ca.pem
            - name: FEDVRU_DATASET
              value: synthetic
            - name: FEDVRU_DATA_PATH
              value: /data/ethucy
            - name: FEDVRU_LONG_POLL_S
              value: "10"
            - name: FEDVRU_MAX_BACKOFF_S
              value: "5"
          volumeMounts:
            - name: tokens
              mountPath: /var/lib/fedvru/tokens
              readOnly: true
            - name: ca
              mountPath: /var/lib/fedvru/ca
              readOnly: true
            - name: data
              mountPath: /data/ethucy
              readOnly: true
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
      volumes:
        - name: tokens
          secret:
            secretName: fedvru-vehicle-tokens
            defaultMode: 0440
        - name: ca
          secret:
            secretName: fedvru-ca
        # Real ETH/UCY files instead of synthetic crowds: set FEDVRU_DATASET=ethucy and put
        # the files on a ReadOnlyMany volume here.
        - name: data
          emptyDir: {}
