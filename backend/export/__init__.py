"""The study's export: the codebook, the queries and one writer per format.

Above ``backend.storage`` (it reads the database) and ``backend.study`` (it asks
the study which trial was accepted and which answer is right).
"""
