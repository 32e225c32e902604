"""`aectl dashboard`: a live, read-only web view of the database the workers write.

    progress   what `aectl status` counts, per sweep, the failures' messages, and the running jobs
    results    a sweep's learning curves, sensitivity, best settings and a thesis figure, as JSON,
               each computed by aectl/reports (the same code as `aectl report` and `best-params`)
    cache      answers kept until a job finishes, so that polling browsers cost one small query
    app        the Starlette application: the pages, their JSON endpoints, the static files
    server     binding the socket and running uvicorn

Nothing here writes to the database: the engine is opened read-only, as the reports open it.
The server's libraries are the optional extra ``pip install -e '.[dashboard]'``.
"""
