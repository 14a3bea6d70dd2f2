# The Zenoh router of a run: a Deployment of one pod and a Service on port 7447.
# Every other marl pod connects to tcp/marl-router:7447. To let workers outside the
# cluster join, expose the Service (type LoadBalancer or NodePort) and point their
# --connect at that address (with the worker login and the run secret of the same Secret).
#
# The router runs router-auth.json5: every client logs in as its role of the run and may touch
# only that run's keys (deploy/zenoh/README.md). Its config and logins come from the Secret
# marl-secrets, made from the bundle of deploy/make-secrets.sh:
#   deploy/make-secrets.sh                                   # deploy/secrets/, run "default"
#   kubectl create secret generic marl-secrets --from-file=deploy/secrets/
# Each pod mounts only its own files of it: this one router-auth.json5 and credentials.txt (and
# client-monitor.json5, so that `kubectl exec` can run a monitor here).
#
# The router is a single Zenoh router with no state worth keeping: when it restarts,
# clients reconnect by themselves and re-declare their subscriptions.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-router
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000          # the Secret's files (mode 0440) are readable by the marl user
      containers:
        - name: router
          image: marl-zenoh:latest   # build with deploy/docker/Dockerfile, push to your registry
          imagePullPolicy: IfNotPresent
          args:
            - router
            - --config
            - /etc/marl-secret/router-auth.json5
            - --listen
            - tcp/0.0.0.0:7447
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            initialDelaySeconds: 10
            periodSeconds: 20
          resources:
            requests:
              cpu: "500m"
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: secrets
              mountPath: /etc/marl-secret
              readOnly: true
            # router-auth.json5 names deploy/zenoh/credentials.txt, relative to /app.
            - name: secrets
              mountPath: /app/deploy/zenoh/credentials.txt
              subPath: credentials.txt
              readOnly: true
      volumes:
        - name: secrets
          secret:
            secretName: marl-secrets
            defaultMode: 0440
            items:
              - key: router-auth.json5
                path: router-auth.json5
              - key: credentials.txt
                path: credentials.txt
              - key: client-monitor.json5
                path: client-monitor.json5
---
apiVersion: v1
kind: Service
metadata:
  name: marl-router
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
