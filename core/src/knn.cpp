// knn: implementation pending.
