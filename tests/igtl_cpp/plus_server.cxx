// "PlusServer" for the kneenav interop test: messages packed by the reference OpenIGTLink
// C++ library; it listens, accepts one client (kneenav serve --tracker) and streams what
// stdin says. The listening socket is plain POSIX with SO_REUSEADDR (as PlusServer's newer
// OpenIGTLink sets): Debian's igtl::ServerSocket (1.11) lacks it, so a server restarted on
// the same port would fail to bind while the old connection is in TIME_WAIT.
// Usage: plus_server PORT. Commands on stdin, one per line (each answered "ok"):
//   accept                 wait (10 s at most) for the client to connect
//   T DEVICE m00 .. m23    send TRANSFORM DEVICE (3 x 4 rows, row-major; last row 0 0 0 1)
//   S DEVICE TEXT          send STRING DEVICE TEXT (PLUS replies to commands this way)
//   quit                   close the connection and the listening socket, exit
#include <csignal>
#include <iostream>
#include <sstream>

#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include "igtlOSUtil.h"
#include "igtl_common.h"

static int Listen(int port) {
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  int on = 1;
  setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &on, sizeof(on));
  sockaddr_in addr = {};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = htons(port);
  if (fd < 0 || bind(fd, (sockaddr*)&addr, sizeof(addr)) < 0 || listen(fd, 4) < 0) return -1;
  return fd;
}

// Wait up to 10 s for the client; its descriptor or -1.
static int Accept(int server) {
  timeval tv = {10, 0};
  fd_set set;
  FD_ZERO(&set);
  FD_SET(server, &set);
  if (select(server + 1, &set, 0, 0, &tv) <= 0) return -1;
  return accept(server, 0, 0);
}

static bool SendAll(int fd, igtl::MessageBase* m) {
  m->Pack();
  const char* p = (const char*)m->GetPackPointer();
  size_t n = m->GetPackSize();
  while (n) {
    ssize_t k = send(fd, p, n, MSG_NOSIGNAL);
    if (k <= 0) return false;
    p += k, n -= k;
  }
  return true;
}

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: plus_server PORT\n");
    return 2;
  }
  std::signal(SIGPIPE, SIG_IGN);
  int server = Listen(std::atoi(argv[1]));
  if (server < 0) {
    std::printf("cannot listen on port %s\n", argv[1]);
    return 1;
  }
  std::printf("listening\n");
  std::fflush(stdout);
  int sock = -1;
  std::string line;
  unsigned int sent = 0;
  while (std::getline(std::cin, line)) {
    std::istringstream in(line);
    std::string what, device;
    in >> what;
    if (what == "accept") {
      sock = Accept(server);
      std::printf(sock >= 0 ? "ok accepted\n" : "no client\n");
    } else if (what == "T" && sock >= 0) {
      in >> device;
      igtl::Matrix4x4 mat;
      igtl::IdentityMatrix(mat);
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) in >> mat[i][j];
      igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
      m->SetDeviceName(device.c_str());
      m->SetMatrix(mat);
      igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
      ts->GetTime();
      m->SetTimeStamp(ts);
      std::printf(SendAll(sock, m) ? "ok %u\n" : "lost\n", ++sent);
    } else if (what == "S" && sock >= 0) {
      in >> device;
      std::string text;
      std::getline(in, text);
      igtl::StringMessage::Pointer m = igtl::StringMessage::New();
      m->SetDeviceName(device.c_str());
      m->SetString(text.c_str());
      std::printf(SendAll(sock, m) ? "ok\n" : "lost\n");
    } else if (what == "quit") {
      break;
    } else {
      std::printf("error %s\n", line.c_str());
    }
    std::fflush(stdout);
  }
  if (sock >= 0) close(sock);
  close(server);
  return 0;
}
