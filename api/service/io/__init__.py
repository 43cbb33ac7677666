"""The endpoints' requests and answers: multipart fields, uploads read within their limits, uploaded
bytes made into geometry inputs, the JSON bodies (schemas), depth maps rendered as answers."""
